"""The hypothesis profile and the shared fixtures (the helpers to import: ``tests/helpers.py``)."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, settings

from stigmarl import methods, progress
from tests.helpers import ENGINES

# Derandomized so CI never flakes; no deadline because the first call of a numba kernel
# compiles (or loads its cache) and can take seconds.
settings.register_profile(
    "ci",
    deadline=None,
    max_examples=30,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")


@pytest.fixture(params=ENGINES, ids=lambda cls: cls.__name__)
def engine_cls(request: pytest.FixtureRequest) -> type:
    """The engine class under test: the compiled ``Engine`` and the ``ReferenceEngine``."""
    return request.param


@pytest.fixture(autouse=True)
def _no_progress_lines(monkeypatch: pytest.MonkeyPatch) -> None:
    """No minute-by-minute progress lines in a command's stderr (a first compile on a cold
    cache can take a minute; ``tests/test_progress.py`` tests the lines with ``log_every``)."""
    monkeypatch.setattr(progress, "LOG_EVERY", math.inf)


@pytest.fixture(autouse=True)
def _method_registry_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    """Methods a test registers (the custom-method example's, say) are gone after it: a later
    test in the same worker sees the built-in registry (its names, its colours)."""
    monkeypatch.setattr(methods, "_REGISTRY", dict(methods._REGISTRY))
