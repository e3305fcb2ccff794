"""Reading and writing: datasets (the native layout and the importers), recordings, exports,
plots and atomic file writes. Imports sg2loc.core and sg2loc.sim.
"""
