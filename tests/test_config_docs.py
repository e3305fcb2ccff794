"""Config field docs: complete, and parsed once even when many viewers ask at the same time."""

import threading

import sg2loc.core.config as C


def test_every_preset_field_is_documented():
    docs = C.field_docs()
    keys = []
    for k, v in C.preset("paper").to_dict().items():
        keys += [f"{k}.{kk}" for kk in v] if isinstance(v, dict) else [k]
    assert len(keys) > 40
    assert [k for k in keys if not docs.get(k)] == []


def test_field_docs_parse_once_under_concurrency(monkeypatch):
    """Regression: CPython 3.11's ast.parse raised "AST constructor recursion depth mismatch"
    when 8 explorer viewers were built at once (each asked for the docs); now the source is
    parsed once, under a lock, and every caller gets the same docs."""
    calls = []
    real = C._parse_field_docs

    def counting():
        calls.append(1)
        return real()

    monkeypatch.setattr(C, "_FIELD_DOCS", None)
    monkeypatch.setattr(C, "_parse_field_docs", counting)
    out, errors = [], []
    barrier = threading.Barrier(16)

    def ask():
        barrier.wait()
        try:
            out.append(C.field_docs())
        except Exception as e:  # noqa: BLE001 - the test reports it
            errors.append(e)

    threads = [threading.Thread(target=ask) for _ in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(calls) == 1 and len(out) == 16
    assert all(d == out[0] for d in out) and out[0]["observation.sigma"]
    out[0]["observation.sigma"] = "changed"
    assert C.field_docs()["observation.sigma"] != "changed"  # callers get copies
