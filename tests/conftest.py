"""Shared fixtures."""

from __future__ import annotations

import os

import pytest

from worldsim import kernels


def backend_missing(name: str) -> None:
    """Skip a test that needs kernel backend ``name`` where it is not built, or fail it where
    ``SWARM_REQUIRE_BACKENDS`` (comma-separated, set by CI) says it must be: a broken build
    must not pass as a skip."""
    if name in kernels.available():
        return
    if name in os.environ.get("SWARM_REQUIRE_BACKENDS", "").split(","):
        pytest.fail(f"the {name} kernels are not available, and SWARM_REQUIRE_BACKENDS requires them")
    pytest.skip(f"the {name} kernels are not available here")


@pytest.fixture(params=kernels.BACKENDS)
def each_backend(request, monkeypatch):
    """Run the test once per kernel backend (C and numba); a backend not built here is skipped."""
    backend_missing(request.param)
    monkeypatch.setattr(kernels, "backend", lambda: request.param)
    return request.param
