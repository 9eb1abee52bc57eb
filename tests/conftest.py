"""Shared fixtures."""

from __future__ import annotations

import os
import signal

import pytest

from worldsim import kernels

# A suite started in the background by a shell without job control (`cmd &` in a script)
# inherits SIGINT ignored, and Python then installs no Ctrl-C handler: the tests of Ctrl-C
# (a signal this process sends itself) would fail for the way they were started. They need
# what a terminal gives.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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
