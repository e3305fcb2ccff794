"""The method itself (the paper's SG2Loc): configuration, geometry, the scene graph, the ray
caster, encoders, the observation model, the particle filter, the localizer and its final
refinements. Imports nothing from the other subpackages (tests/test_import_graph.py).
"""
