"""app.session.spec: turning requested settings into configs, with one-line errors."""

from __future__ import annotations

import pytest

from app.session import SessionError, flatten_config
from app.session.spec import _short, check_seed, make_config, make_encoder_config


def test_make_config_applies_overrides_and_the_seed_and_names_bad_ones():
    cfg = make_config("ci", {"observation.sigma": 0.45}, 7)
    assert cfg.observation.sigma == 0.45 and cfg.seed == 7
    assert flatten_config(cfg)["observation.sigma"] == 0.45 and isinstance(flatten_config(cfg)["patch_grid"], list)
    with pytest.raises(SessionError) as e:
        make_config("no-such-preset", {}, None)
    assert e.value.status == 400 and "\n" not in e.value.message
    with pytest.raises(SessionError):
        make_config("ci", {"observation.nope": 1}, None)


def test_make_encoder_config_checks_names_and_ranges():
    enc = make_encoder_config({"kind": "simulated", "accuracy": "0.5", "noise": 2}, 3)
    assert (enc.accuracy, enc.noise, enc.seed) == (0.5, 2.0, 3)
    for bad, msg in (({"sharpness": 1}, "unknown encoder setting 'sharpness'"),
                     ({"accuracy": "x"}, "encoder.accuracy must be a number"),
                     ({"accuracy": 1.5}, r"encoder.accuracy must be in \[0, 1\]"),
                     ({"noise": 6}, r"encoder.noise must be in \[0, 5\]"),
                     ({"noise": float("nan")}, "encoder.noise must be in")):
        with pytest.raises(SessionError, match=msg):
            make_encoder_config(bad, 0)


def test_check_seed_and_short_values():
    assert check_seed("12") == 12
    for bad in ("x", -1, 2 ** 32):
        with pytest.raises(SessionError, match="seed must be"):
            check_seed(bad)
    assert _short(0.123456) == "0.1235" and _short([16, 9]) == "16,9" and _short("a") == "a"
