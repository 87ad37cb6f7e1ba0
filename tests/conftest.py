"""Shared fixtures: the real recordings in ../shared (skipped with a clear message when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def real_tof_recording() -> Path:
    """The real ifm O3D303 plastic-pallet recording (59 frames), if this checkout has ../shared."""
    path = SHARED_DATA / "real-tof-plastic-pallet"
    if not (path / "camera.json").exists():
        pytest.skip(f"real recording not available: {path} is absent (it lives in ../shared, never in the product)")
    return path


def untimed_estimator(**overrides):
    """Estimator settings without the frame time budget: for tests that assert what the estimator finds, which
    must not depend on how fast (or how loaded) the machine running them is (a loaded 2-core CI machine cut a
    type-gma frame's optional steps and failed it). The budget itself is tested in test_frame_budget.py."""
    from appliance.settings import EstimatorSettings

    return EstimatorSettings(frame_budget_ms=0.0, **overrides)


def untimed(settings):
    """``settings`` without the frame time budget (``frame_budget_ms`` 0): for tests that compare a replay with
    a committed golden, whose frames must not depend on how fast (or how loaded) the machine running them is."""
    import dataclasses

    return dataclasses.replace(settings, estimator=dataclasses.replace(settings.estimator, frame_budget_ms=0.0))
