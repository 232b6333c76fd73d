"""Shared fixtures. Tests are hermetic: no network, outputs under tmp_path, data fabricated by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO.parent / "shared" / "assets" / "meshes"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def shared_meshes() -> Path:
    """The real scanned textured meshes beside the checkout; tests using them skip when absent."""
    if not SHARED_MESHES.is_dir() or not any(SHARED_MESHES.glob("*/textured.obj")):
        pytest.skip(f"shared meshes not found at {SHARED_MESHES}")
    return SHARED_MESHES


@pytest.fixture(autouse=True)
def _hermetic_env(monkeypatch, tmp_path):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("THOR2EXP_OUTPUTS", str(tmp_path / "outputs"))
    yield
