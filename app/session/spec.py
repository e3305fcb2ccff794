"""What a session is opened on, its errors, and how requested settings become configs.

The shared vocabulary of the session package: every other module of it imports this one,
and this one imports none of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from sg2loc.core.config import DEFAULT_PRESET, ConfigError, LocalizerConfig, preset as make_preset, with_overrides
from sg2loc.core.encoders import SimulatedEncoderConfig

if TYPE_CHECKING:
    from sg2loc.core.localizer import Snapshot

UNITS = ("phase", "frame", "round", "all")
# DEFAULT_PRESET (re-exported): the library's, so the explorer, the REST API and the CLI agree
DEFAULT_LENGTH = 10
MAX_HISTORY = 5000  #: snapshots kept per session (oldest dropped beyond)
ENCODER_FIELDS = ("accuracy", "same_class_share", "noise")


class SessionError(Exception):
    """A request the session cannot honour; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.message = message
        self.status = status


class Listener(Protocol):
    def on_snapshot(self, session: Any, snap: "Snapshot") -> None: ...

    def on_event(self, session: Any, kind: str, info: dict) -> None: ...


@dataclass
class SessionSpec:
    """What a session is opened on. ``None`` fields take defaults from the scene."""

    scene: str
    sequence: str | None = None
    start: int = 0
    length: int | None = None
    preset: str = DEFAULT_PRESET
    overrides: dict = field(default_factory=dict)
    seed: int | None = None
    encoder: dict = field(default_factory=dict)  #: kind (ENCODER_KINDS; default learned), accuracy, same_class_share, noise


@dataclass(frozen=True)
class LearnedOptions:
    """How sessions get learned encoders (the server's ``--encoder-preset``; tests: a fast config)."""

    config: Any = None  #: a sg2loc.learned.LearnedEncoderConfig; None: its default
    cache_dir: str | None = None  #: None: sg2loc.learned.default_cache_dir()


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def flatten_config(cfg: LocalizerConfig) -> dict[str, Any]:
    """LocalizerConfig -> {"observation.sigma": 0.2, ...} (tuples as lists)."""
    out: dict[str, Any] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = _plain(v)

    walk(cfg.to_dict(), "")
    return out


def _short(v) -> str:
    """A setting's value, short (floats to 4 significant digits): branch notes, the history."""
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return ",".join(_short(x) for x in v)
    return str(v)


def make_config(preset_name: str, overrides: dict | None, seed: int | None) -> LocalizerConfig:
    """The preset with dotted-key ``overrides`` and ``seed`` applied; SessionError when bad."""
    try:
        cfg = make_preset(preset_name or DEFAULT_PRESET)
        ov = dict(overrides or {})
        if seed is not None:
            ov["seed"] = int(seed)
        return with_overrides(cfg, ov)
    except ConfigError as e:
        raise SessionError(str(e), 400) from None
    except (TypeError, ValueError) as e:
        raise SessionError(f"bad override: {e}", 400) from None


def make_encoder_config(encoder: dict | None, seed: int) -> SimulatedEncoderConfig:
    """The simulated encoder's settings (ENCODER_FIELDS, each range-checked) for ``seed``."""
    enc = {k: v for k, v in (encoder or {}).items() if k != "kind"}  # the kind: EncoderChoice.check_kind
    bad = sorted(set(enc) - set(ENCODER_FIELDS))
    if bad:
        raise SessionError(f"unknown encoder setting {bad[0]!r} (known: {', '.join(ENCODER_FIELDS)})")
    vals = {}
    for k, v in enc.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise SessionError(f"encoder.{k} must be a number, got {v!r}") from None
        lo, hi = (0.0, 1.0) if k != "noise" else (0.0, 5.0)
        if not (lo <= f <= hi) or not np.isfinite(f):
            raise SessionError(f"encoder.{k} must be in [{lo:g}, {hi:g}], got {v!r}")
        vals[k] = f
    return SimulatedEncoderConfig(seed=int(seed), **vals)


def check_seed(seed) -> int:
    try:
        s = int(seed)
    except (TypeError, ValueError):
        raise SessionError(f"seed must be an integer, got {seed!r}") from None
    if not 0 <= s < 2 ** 32:
        raise SessionError(f"seed must be in [0, 2^32), got {seed!r}")
    return s
