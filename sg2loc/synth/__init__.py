"""Deterministic synthetic sample scenes: procedural rooms, a detailed model for rendering query
sequences (RGB, sensor depth, instance labels, GT poses, drifting odometry) and a coarse scene-graph
map derived from it. Entry point: `build_samples(out_dir, seed=0)`."""
from .build import build_samples, build_scene

__all__ = ["build_samples", "build_scene"]
