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
