"""What is built on the method to measure it: evaluation windows and benchmarks, the batch
engines (threads, Ray), the speed harness, map merging, retrieval and the observation inspector.
Imports the layers below it (core, sim, io, learned), never the CLI.
"""
