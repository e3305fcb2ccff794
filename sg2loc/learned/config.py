"""The learned patch encoder's configuration (docs/learned-encoder.md).

Every field but the output ones (``OUTPUT_FIELDS``: how the trained network's probabilities
become patch embeddings) changes the trained weights, so those are the cache key; changing an
output field reuses the weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

#: Fields read only when encoding: not part of the weights' cache key (encoder.cache_key).
OUTPUT_FIELDS = ("min_confidence", "embedding_mode", "encode_threads")
#: Fields added after the key format, with the value that behaves exactly as before they
#: existed: left out of the key and the stored record at that value (even where the default
#: is another one now, as for ``ensemble``), so earlier cache and shipped files stay valid.
LATER_FIELDS = {"occluders": 0.0, "render_supersample": 1, "encode_threads": 1, "ensemble": 1,
                "depth_input": "metric", "depth_members": 0}


@dataclass(frozen=True)
class LearnedEncoderConfig:
    # ---- training views (views.py)
    n_views: int = 1500
    """Training views rendered from the map (plus ``n_holdout`` held out for validation)."""
    n_holdout: int = 80
    """Extra rendered views never trained on: the held-out render accuracy is measured on them."""
    height_range: tuple[float, float] = (1.0, 1.8)
    """Camera height above the floor (m), uniform: hand-held poses like the filter's."""
    pitch_range_deg: tuple[float, float] = (-35.0, 10.0)
    """Camera pitch (deg, positive looks up), uniform."""
    roll_range_deg: float = 5.0
    """Camera roll (deg), uniform in +-this."""
    zoom_levels: tuple[float, ...] = (0.9, 1.0, 1.12)
    """Focal-length factors the views are rendered at (equal shares): scale augmentation."""
    min_clearance: float = 0.3
    """A camera closer than this (m) to the map along any of 14 directions is rejected."""
    min_hit_fraction: float = 0.8
    """A view whose rays hit the map less often than this is rejected (outside the room, holes)."""
    hfov_deg: float = 60.0
    """Horizontal field of view of the training camera when no query camera is given."""
    render_supersample: int = 1
    """Rays per view pixel along each axis (s x s): > 1 renders finer and downsamples as a
    photo is (area mean), so renders and photos are resampled alike (views.render_views)."""
    input_width: int = 64
    """Network input width (px); the input is (cols s) x (rows s) for the patch grid
    (cols, rows), s = 2 or a multiple of 4, closest to input_width / cols."""
    # ---- network (model.py)
    use_depth: bool = False
    """Feed the query's depth (and its validity) to the network as well as RGB."""
    depth_input: str = "metric"
    """With ``use_depth``, what the depth channel holds: "metric" (Z x 0.25 per metre) or
    "relative" (log depth minus its hole-aware local mean over a quarter of the image: which
    surfaces stand in front of their surroundings, without the room's metric layout)."""
    width: int = 64
    """Channels of the network's context layers (at stride 8)."""
    emb_dim: int = 32
    """Dimension of the network's internal patch embedding (the cosine classifier's space)."""
    global_context: bool = True
    """Add the image's pooled features to every position (which room corner is this?)."""
    spatial_context: bool = False
    """Also give the head the view's layout (context pooled on a 4 x 3 grid) and each
    patch's image coordinates."""
    logit_scale: float = 10.0
    """Inverse temperature of the cosine classifier (1 / tau)."""
    # ---- training (train.py)
    steps: int = 1500
    """Optimiser steps."""
    batch_size: int = 24
    """Views per step."""
    lr: float = 3e-3
    """Peak learning rate of the one-cycle schedule (AdamW)."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    label_smoothing: float = 0.05
    """Cross-entropy label smoothing."""
    hflip: bool = False
    """Mirror views (and their labels) at random. Off: a mirrored room is not the map."""
    input_blur: float = 0.7
    """Gaussian blur (px, at network input size) applied to every image, render or photo
    alike: vertex-coloured meshes are blurry."""
    photometric: float = 0.6
    """Strength of the photometric augmentation (0 = none, 1 = the documented ranges)."""
    depth_noise: float = 1.0
    """Strength of the depth augmentation (noise, holes, quantisation; 0 = none)."""
    occluders: float = 0.0
    """Share of training views with 1-3 random blobs pasted over them (filled like mesh
    holes, the patches they cover labelled "none"): unmapped clutter and moved objects,
    which renders of the map never show (train.paste_occluders)."""
    # ---- output (encoder.py)
    min_confidence: float = 0.0
    """Patches whose top object probability is below this are invalid (as "none" ones)."""
    embedding_mode: str = "weighted"
    """"weighted": the probability-weighted map embeddings; "top": the top object's."""
    encode_threads: int = 1
    """Torch threads while encoding a frame (restored afterwards). One: the network is small,
    and a second OpenMP thread that must wait for a core busy with other work makes every
    frame many times slower (docs/learned-encoder.md, "Time")."""
    seed: int = 0
    """Seed of pose sampling, augmentation and weight initialisation."""
    ensemble: int = 2
    """Networks whose softmax outputs are averaged: members trained exactly as a single
    network with seeds ``seed``, ``seed + 1``, ... (each its own cache file, the first the
    single network's), so K networks take K times the training and encoding time. Averaging
    members reduces the spread between training runs of one recipe, which decides rotations
    at the 2° threshold (docs/learned-encoder.md, "Instances"). Two by default; 1 (the preset
    ``single``) halves the time."""
    depth_members: int = 0
    """Of the ``ensemble`` members, the last this many (fewer than ``ensemble``: member 0 is
    always as configured) see the query's depth as relative depth (``use_depth``,
    ``depth_input="relative"``); the others are as configured. Each is still its own
    single-network file. 0 by default: one relative-depth member names more patches
    right on hull-piece maps but localised no better (docs/learned-encoder.md, "A
    relative-depth member")."""
    threads: int = 2
    """Torch threads while training (restored afterwards). Two on an idle
    2-core machine: 0.17 s per ScanNet step against 0.20 s with one (augmentation shares the
    cores on its own thread); on a machine busy with other jobs one thread can be faster,
    because OpenMP threads wait for each other."""

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    def stable_dict(self) -> dict:
        """``to_dict`` without the ``LATER_FIELDS`` that are at their earlier behaviour: the
        record a weights file stores, so a file trained the same way is byte-identical to one
        written before those fields existed (the shipped encoders)."""
        d = self.to_dict()
        for f, earlier in LATER_FIELDS.items():
            if d[f] == earlier:
                del d[f]
        return d

    def weights_dict(self) -> dict:
        """What one network's trained weights depend on (the cache key): ``stable_dict`` of
        this config with the output fields at their defaults (so the older ones are keyed at
        their defaults and ``encode_threads``, a later field, is left out) and ``ensemble`` 1
        (an ensemble is its members, each keyed by its own ``members()`` config)."""
        defaults = LearnedEncoderConfig()
        return replace(self.members()[0], **{f: getattr(defaults, f) for f in OUTPUT_FIELDS}).stable_dict()

    def members(self) -> list["LearnedEncoderConfig"]:
        """The single-network configs of an ensemble (seeds ``seed``, ``seed + 1``, ...; the
        last ``depth_members`` with relative depth input); ``[self]`` when ``ensemble`` is 1."""
        if self.ensemble == 1:
            return [self]
        first_depth = self.ensemble - self.depth_members
        return [replace(self, ensemble=1, depth_members=0, seed=self.seed + i,
                        **({"use_depth": True, "depth_input": "relative"} if i >= first_depth else {}))
                for i in range(self.ensemble)]

    def with_output_of(self, other: "LearnedEncoderConfig") -> "LearnedEncoderConfig":
        """This (training) config with ``other``'s output fields."""
        return replace(self, **{f: getattr(other, f) for f in OUTPUT_FIELDS})

    @classmethod
    def from_dict(cls, d: dict) -> "LearnedEncoderConfig":
        """A config from ``to_dict`` output; missing fields take their defaults."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"learned encoder config: unknown field {unknown[0]!r}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    @classmethod
    def from_record(cls, d: dict) -> "LearnedEncoderConfig":
        """The config a weights file's record (``stable_dict``) stores: a later field that is
        missing was at its earlier value (a stored file is one network, ``ensemble`` 1)."""
        return cls.from_dict({**LATER_FIELDS, **d})

    def validate(self) -> "LearnedEncoderConfig":
        checks = [
            (self.n_views >= 1 and self.n_holdout >= 0, "n_views must be >= 1 and n_holdout >= 0"),
            (0 < self.height_range[0] <= self.height_range[1], "height_range must be 0 < lo <= hi"),
            (self.pitch_range_deg[0] <= self.pitch_range_deg[1], "pitch_range_deg must be lo <= hi"),
            (len(self.zoom_levels) >= 1 and min(self.zoom_levels) > 0, "zoom_levels must be > 0"),
            (0 <= self.min_hit_fraction <= 1, "min_hit_fraction must be in [0, 1]"),
            (1 < self.hfov_deg < 170, "hfov_deg must be in (1, 170)"),
            (self.input_width >= 16, "input_width must be >= 16"),
            (1 <= self.render_supersample <= 8, "render_supersample must be in 1..8"),
            (self.width >= 4 and self.emb_dim >= 2, "width must be >= 4 and emb_dim >= 2"),
            (self.steps >= 1 and self.batch_size >= 1, "steps and batch_size must be >= 1"),
            (self.lr > 0 and self.weight_decay >= 0, "lr must be > 0, weight_decay >= 0"),
            (0 <= self.label_smoothing < 1, "label_smoothing must be in [0, 1)"),
            (0 <= self.min_confidence <= 1, "min_confidence must be in [0, 1]"),
            (0 <= self.occluders <= 1, "occluders must be in [0, 1]"),
            (self.depth_input in ("metric", "relative"), "depth_input must be 'metric' or 'relative'"),
            (self.use_depth or self.depth_input == "metric", "depth_input='relative' needs use_depth=true"),
            (self.embedding_mode in ("weighted", "top"), "embedding_mode must be 'weighted' or 'top'"),
            (self.threads >= 1 and self.encode_threads >= 1, "threads and encode_threads must be >= 1"),
            (1 <= self.ensemble <= 8, "ensemble must be in 1..8"),
            (0 <= self.depth_members < self.ensemble or self.depth_members == 0,
             "depth_members must be 0 or below ensemble (member 0 reads RGB only)"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"learned encoder config: {msg}")
        return self


#: Named presets: "default" (the measured configuration: two networks, softmax averaged; on
#: ScanNet's every-window evaluation one network gives 0.87 same-scan and 0.57 / 0.61 rescan,
#: two 1.00 and 0.70, docs/learned-encoder.md, "Instances"), "single" (one of them: half the
#: training and encoding time), "tiny" (one small network in a few seconds, for tests).
PRESETS = {
    "default": LearnedEncoderConfig(),
    "single": LearnedEncoderConfig(ensemble=1),
    "tiny": LearnedEncoderConfig(n_views=100, n_holdout=30, steps=100, batch_size=8, width=16,
                                 emb_dim=16, lr=1e-2, photometric=0.3, depth_noise=0.5, ensemble=1),
}


def preset(name: str = "default", **overrides) -> LearnedEncoderConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown learned encoder preset {name!r} (use {', '.join(PRESETS)})")
    return replace(PRESETS[name], **overrides).validate()
