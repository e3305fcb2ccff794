"""Shared stand-ins for what a real pipeline provides: the class vocabulary, the object-
embedding scheme and the odometry simulation. Used by the synthetic generator (sg2loc.synth)
and the real-data importers (sg2loc.io.datasets) alike; imports only sg2loc.core.
"""
