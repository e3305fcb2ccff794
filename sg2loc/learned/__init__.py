"""A patch encoder trained per map from the map alone (docs/learned-encoder.md).

``load_or_train(scene, grid, config, cache_dir, progress, camera)`` -> LearnedEncoder, a
PatchEncoder that reads only the query's RGB and depth.
"""

from . import recipe
from .config import PRESETS, LearnedEncoderConfig, preset
from .encoder import EncoderByScene, LearnedEncoder, TrainReport, default_cache_dir, map_content_hash, train_encoder
from .choice import load_or_train  # the cache or training: choice.learned_encoder, the one lookup

__all__ = ["EncoderByScene", "LearnedEncoder", "LearnedEncoderConfig", "PRESETS", "TrainReport", "default_cache_dir",
           "load_or_train", "map_content_hash", "preset", "train_encoder"]
