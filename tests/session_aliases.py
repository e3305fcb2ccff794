"""The short fixture names the session-collaborator tests use, defined once: ``root`` (the tiny
sample root, module scope) and ``session`` (a fresh tiny session). A test module imports them:
``from session_aliases import root, session  # noqa: F401`` (pytest finds fixtures a module
imports)."""

import pytest


@pytest.fixture(scope="module")
def root(tiny_sample_root):
    return tiny_sample_root


@pytest.fixture
def session(tiny_session):
    return tiny_session
