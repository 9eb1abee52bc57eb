"""Shared fixtures."""

from __future__ import annotations

import pytest

from worldsim import kernels


@pytest.fixture(params=kernels.BACKENDS)
def each_backend(request, monkeypatch):
    """Run the test once per kernel backend (C and numba); a backend not built here is skipped."""
    if request.param not in kernels.available():
        pytest.skip(f"the {request.param} kernels are not available here")
    monkeypatch.setattr(kernels, "backend", lambda: request.param)
    return request.param
