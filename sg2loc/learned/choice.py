"""Which patch encoder a run uses: simulated, learned or precomputed (docs/learned-encoder.md).

The learned encoder is trained per map; :func:`learned_encoder` finds it in this order
(docs/scene-format.md, "Shipped encoders"):

1. shipped next to the map: ``<root>/<map>/map/encoders/<map>-<key>.npz`` (``sg2loc samples
   build`` writes them for the sample scenes);
2. the cache folder (``$SG2LOC_CACHE_DIR/learned_encoders``, else
   ``~/.cache/sg2loc/learned_encoders``, or ``cache_dir``);
3. trained on the spot from the map and written to the cache.

The key hashes the map's content, the patch grid, the training camera and every config
field that training reads, so a file is used only when it is what training would produce
now; the output fields (``min_confidence``, ``embedding_mode``, ``encode_threads``) are applied on loading.

:class:`LearnedEncoderFactory` gives every evaluation window its map's encoder in whichever
process runs it (sequential, a process pool, Ray): it pickles as its config, and each
process loads the weights from disk once. torch is imported only when a learned encoder is
built.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable, get_type_hints

import numpy as np

from sg2loc.core.config import ConfigError, coerce_setting

ENCODER_KINDS = ("learned", "simulated", "precomputed")  #: the first is every path's default
DEFAULT_ENCODER = "learned"  #: localization from pixels: CLI, REST sessions, explorer, library
UNRECORDED_ENCODER = "simulated"
"""The encoder of a recording written before recordings named theirs: the simulated one, the
only kind then. Only for reading such files back, never a default for a new run."""
ORACLE = "oracle (reads the frame's ground-truth labels)"
"""What the simulated encoder is: it reads each query frame's GT labels, so every number it
gives is an upper bound, never localization from images (docs/results.md)."""
ENCODER_TITLES = {
    "learned": "learned (from pixels)",
    "simulated": ORACLE,
    "precomputed": "precomputed (stored patch features)",
}
"""The name of each encoder kind wherever a user reads it: panels, CLI, tables, API schema."""


def encoder_title(kind: str) -> str:
    """The user-facing name of an encoder kind (the oracle named as one)."""
    return ENCODER_TITLES.get(kind, kind)


def oracle_warning(kind: str, scene_meta: dict | None) -> str | None:
    """A one-line warning when the oracle runs on a real dataset (``meta["real_data"]``), else None."""
    if kind != "simulated" or not (scene_meta or {}).get("real_data"):
        return None
    return ("warning: the simulated encoder is an " + ORACLE + "; on real data its results are an "
            "upper bound, not localization from images (use --encoder learned)")
SHIPPED_FOLDER = "encoders"  #: under a scene's map/ folder
LEARNED_PREFIX = "learned."  #: `--set learned.<field>=<value>` in localize / eval

#: progress(map name, stage, done, total); stage "render" or "train" (sg2loc.learned)
MapProgress = Callable[[str, str, int, int], None]


def shipped_dir(map_folder: str | Path) -> Path:
    """Where a map's shipped learned encoders live: ``<map folder>/encoders``."""
    return Path(map_folder) / SHIPPED_FOLDER


# ------------------------------------------------------------------------------------------
# Configuration


def _coerce(name: str, text: str, typ):
    """A --set value for field ``name`` of type ``typ`` (sg2loc.core.config.coerce_setting, the
    localizer's coercer too); a one-line ValueError in the learned encoder's words."""
    try:
        return coerce_setting(text, typ, name)
    except ConfigError:
        kind = {bool: "true or false", int: "an integer", float: "a number"}.get(typ, "a value")
        if getattr(typ, "__origin__", None) is tuple:
            kind = "comma-separated numbers"
        raise ValueError(f"learned encoder config: {name} must be {kind}, got {text!r}") from None


def learned_config(preset_name: str = "default", overrides: dict | None = None):
    """A validated LearnedEncoderConfig: the named preset (sg2loc.learned.PRESETS) with
    ``overrides`` {field: value or text}; an unknown preset or field is a one-line ValueError."""
    from . import PRESETS, preset

    if preset_name not in PRESETS:
        raise ValueError(f"unknown learned encoder preset {preset_name!r} (use {', '.join(PRESETS)})")
    base = PRESETS[preset_name]
    defaults = {f.name: getattr(base, f.name) for f in fields(base)}
    types = get_type_hints(type(base))
    vals = {}
    for k, v in (overrides or {}).items():
        k = k[len(LEARNED_PREFIX):] if k.startswith(LEARNED_PREFIX) else k
        if k not in defaults:
            raise ValueError(f"unknown learned encoder setting {k!r} (known: {', '.join(defaults)})")
        vals[k] = _coerce(k, v, types[k]) if isinstance(v, str) else v
    return preset(preset_name, **vals)


def split_learned_overrides(items: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    """CLI --set pairs -> (localizer overrides, learned encoder overrides ``learned.*``)."""
    loc = {k: v for k, v in items.items() if not k.startswith(LEARNED_PREFIX)}
    return loc, {k[len(LEARNED_PREFIX):]: v for k, v in items.items() if k.startswith(LEARNED_PREFIX)}


# ------------------------------------------------------------------------------------------
# Lookup: shipped, cached, trained


@dataclass(frozen=True)
class LearnedSource:
    """Where a learned encoder came from (for logs, results.json and the explorer)."""

    map: str
    key: str  #: the cache key (map content, grid, training camera, config)
    source: str  #: "shipped" | "cache" | "trained"
    path: str  #: the weights file
    seconds: float  #: to load (or train and save)
    held_out_accuracy: float | None  #: top-1 on held-out renders, as recorded at training
    networks: int = 1  #: networks averaged (an ensemble: key and path join its members' with "+")
    depth_networks: int = 0  #: of those, the ones that also read the query's depth

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        acc = d["held_out_accuracy"]
        d["held_out_accuracy"] = None if acc is None or not np.isfinite(acc) else round(float(acc), 4)
        d["seconds"] = round(float(d["seconds"]), 3)
        return d


def learned_key(scene, grid, camera, config) -> str:
    """The cache key of ``scene``'s learned encoder for this grid, query camera and config."""
    from .encoder import _check_grid, cache_key
    from .views import training_camera

    cfg = config.validate()
    g = _check_grid(grid)
    return cache_key(scene, g, cfg, training_camera(g, cfg, camera))


def _recorded_accuracy(path: Path) -> float | None:
    """The held-out accuracy stored in a weights file's record (None if absent)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            acc = json.loads(bytes(z["meta"]).decode()).get("held_out_accuracy")
    except Exception:  # noqa: BLE001 - LearnedEncoder.load reports unreadable files
        return None
    return None if acc is None else float(acc)


def _combined_source(sources: list[str]) -> str:
    """An ensemble's source: "trained" if any member is, else the members' common source,
    else "cache" (some shipped, some cached)."""
    if "trained" in sources:
        return "trained"
    return sources[0] if len(set(sources)) == 1 else "cache"


def locate_learned(scene, map_folder: str | Path | None, grid, camera, config,
                   cache_dir: str | Path | None = None) -> tuple[str, Path, str]:
    """(key, path, source) of the file the lookup would use: "shipped" or "cache" when it
    exists, else ("trained", the cache path it would be written to)."""
    from . import default_cache_dir
    from .encoder import cache_path

    if config.ensemble > 1:  # each member is an ordinary single-network file
        found = [locate_learned(scene, map_folder, grid, camera, m, cache_dir) for m in config.members()]
        missing = [f for f in found if f[2] == "trained"]
        return ("+".join(f[0] for f in found), (missing or found)[0][1],
                _combined_source([f[2] for f in found]))
    key = learned_key(scene, grid, camera, config)
    if map_folder is not None:
        p = cache_path(shipped_dir(map_folder), scene, key)
        if p.is_file():
            return key, p, "shipped"
    p = cache_path(Path(cache_dir) if cache_dir is not None else default_cache_dir(), scene, key)
    return key, p, "cache" if p.is_file() else "trained"


def learned_encoder(scene, map_folder: str | Path | None, grid, camera, config=None,
                    cache_dir: str | Path | None = None,
                    progress: Callable[[str, int, int], None] | None = None, force: bool = False):
    """``scene``'s learned encoder (shipped, cached, or trained and cached; see the module
    docstring). ``force``: train anew and overwrite the cache file. -> (LearnedEncoder,
    LearnedSource)."""
    from . import LearnedEncoderConfig, train_encoder
    from .encoder import LearnedEncoder, TrainReport, members_with_progress

    cfg = (config or LearnedEncoderConfig()).validate()
    t0 = time.perf_counter()
    if cfg.ensemble > 1:
        got = [learned_encoder(scene, map_folder, grid, camera, m, cache_dir, mp, force)
               for m, mp in members_with_progress(cfg, progress)]
        accs = [src.held_out_accuracy for _, src in got]
        enc = LearnedEncoder.ensemble_of([e for e, _ in got], cfg, time.perf_counter() - t0)
        acc = None if any(a is None for a in accs) else float(np.mean(accs))
        return enc, LearnedSource(scene.name, "+".join(src.key for _, src in got),
                                  _combined_source([src.source for _, src in got]),
                                  " + ".join(src.path for _, src in got), time.perf_counter() - t0, acc,
                                  len(got), sum(src.depth_networks for _, src in got))
    key, path, source = locate_learned(scene, map_folder, grid, camera, cfg, cache_dir)
    if force and source != "trained":
        key, path, source = locate_learned(scene, None, grid, camera, cfg, cache_dir)
        source = "trained"
    if source == "trained":
        enc = train_encoder(scene, grid, cfg, camera, progress)
        enc.save(path, key)
        acc = enc.report.held_out_accuracy
        enc.report = replace(enc.report, path=path, seconds=time.perf_counter() - t0)
    else:
        enc = LearnedEncoder.load(path, scene, cfg)
        acc = _recorded_accuracy(path)
        enc.report = TrainReport(True, time.perf_counter() - t0, 0.0, 0.0,
                                 float("nan") if acc is None else acc, path)
    return enc, LearnedSource(scene.name, key, source, str(path), time.perf_counter() - t0, acc,
                              depth_networks=int(cfg.use_depth))


def load_or_train(scene, grid, config=None, cache_dir: str | Path | None = None,
                  progress: Callable[[str, int, int], None] | None = None, camera=None):
    """The encoder for ``scene`` and ``grid`` from the cache, or trained and cached: the one
    lookup (:func:`learned_encoder`) without a map folder, so no shipped file is looked for.

    ``camera``: the query camera (its field of view and aspect are used for the training
    views; any resolution), else a ``config.hfov_deg`` pinhole with the grid's aspect.
    ``cache_dir``: default :func:`~sg2loc.learned.encoder.default_cache_dir`;
    ``progress(stage, done, total)``. -> LearnedEncoder (its ``report`` says cached or trained).
    """
    return learned_encoder(scene, None, grid, camera, config, cache_dir, progress)[0]


# ------------------------------------------------------------------------------------------
# Per-window encoders for the evaluation


class EncoderFactory:
    """Builds the encoder of each evaluation window (``run_window``); a subclass must pickle
    cheaply (engines send it to every worker)."""

    name = "factory"

    def for_window(self, root, pairing, cfg, scene, window):
        raise NotImplementedError

    def prepare(self, root, pairings, cfg, progress: MapProgress | None = None) -> list[dict]:
        """Make every encoder the pairings need available (train them here, once, before the
        workers start); -> one record per encoder."""
        return []

    def describe(self) -> dict:
        return {}


_LOADED: dict = {}  #: this process's learned encoders (every engine worker keeps its own)
_MAX_LOADED = 16


@dataclass(frozen=True)
class LearnedEncoderFactory(EncoderFactory):
    """The learned encoder of each window's map, for the window's camera and the config's
    patch grid (see the module docstring for the lookup)."""

    config: object = None  #: LearnedEncoderConfig (None: the default)
    cache_dir: str | None = None  #: None: sg2loc.learned.default_cache_dir()

    name = "learned"

    def _cfg(self):
        from . import LearnedEncoderConfig

        return (self.config or LearnedEncoderConfig()).validate()

    def get(self, root, map_scene: str, grid, camera, scene=None,
            progress: Callable[[str, int, int], None] | None = None):
        """(LearnedEncoder, LearnedSource) of ``map_scene``, loaded once per process."""
        cfg = self._cfg()
        memo = (str(Path(root.root).resolve()), map_scene, tuple(int(v) for v in grid),
                json.dumps(camera.to_dict(), sort_keys=True), cfg, self.cache_dir)
        if memo not in _LOADED:
            scene = scene if scene is not None else root.scene_graph(map_scene)
            got = learned_encoder(scene, Path(root.root) / map_scene / "map", grid, camera, cfg,
                                  self.cache_dir, progress)
            if len(_LOADED) >= _MAX_LOADED:
                _LOADED.pop(next(iter(_LOADED)))
            _LOADED[memo] = got
        return _LOADED[memo]

    def for_window(self, root, pairing, cfg, scene, window):
        return self.get(root, pairing.map_scene, cfg.patch_grid, window.intrinsics, scene)[0]

    def prepare(self, root, pairings, cfg, progress: MapProgress | None = None) -> list[dict]:
        out, seen = [], set()
        for pr in pairings:
            for seq in root.scenes[pr.query_scene].sequences:
                cam = root.sequence(pr.query_scene, seq).intrinsics
                k = (pr.map_scene, json.dumps(cam.to_dict(), sort_keys=True))
                if k in seen:
                    continue
                seen.add(k)
                cb = None if progress is None else (lambda st, d, t, m=pr.map_scene: progress(m, st, d, t))
                _, src = self.get(root, pr.map_scene, cfg.patch_grid, cam, progress=cb)
                out.append({**src.as_dict(), "grid": [int(v) for v in cfg.patch_grid], "camera": cam.to_dict()})
        return out

    def describe(self) -> dict:
        return {"config": self._cfg().to_dict()}
