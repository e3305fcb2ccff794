"""Localization sessions of the explorer and the REST API (docs/architecture.md, "app").

A :class:`Session` (``core``) owns the worker thread, the command queue, stepping, config and
the snapshot history; its feature concerns are collaborators in their own modules:
``branches`` (timeline), ``compare`` (A/B), ``kidnap`` (teleport, pose estimate, re-init),
``recordings``, ``encoders`` (encoder choice, learned-encoder training). ``manager`` holds
the server's SessionManager, ``summary`` the JSON views of snapshots, ``spec`` the shared
names (SessionSpec, SessionError, config parsing). Every name callers import from
``app.session`` is re-exported here.
"""

from .branches import Branch, Timeline
from .compare import Comparison
from .core import Session
from .encoders import EncoderChoice, encoder_info
from .kidnap import Kidnap, teleported_window
from .manager import SessionLimitError, SessionManager
from .recordings import Recordings
from .spec import (DEFAULT_LENGTH, DEFAULT_PRESET, ENCODER_FIELDS, MAX_HISTORY, UNITS, LearnedOptions, Listener,
                   SessionError, SessionSpec, _short, flatten_config)
from .summary import encoder_label, encoders_label, predicted_confidence, snapshot_summary

__all__ = [
    "Branch", "Comparison", "DEFAULT_LENGTH", "DEFAULT_PRESET", "ENCODER_FIELDS", "EncoderChoice", "Kidnap", "encoder_info",
    "LearnedOptions", "Listener", "MAX_HISTORY", "Recordings", "Session", "SessionError", "SessionLimitError",
    "SessionManager", "SessionSpec", "Timeline", "UNITS", "flatten_config", "predicted_confidence",
    "snapshot_summary", "teleported_window", "encoder_label", "encoders_label", "_short",
]
