"""Shared fixtures. Tests are hermetic: no network, outputs under tmp_path, data fabricated by the tests."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPO.parent / "shared" / "assets" / "meshes"


def shared_dir() -> Path:
    """The shared folder beside the checkout (meshes, the THOR parity set): ``$THOR2EXP_SHARED``, else
    ``<repo>/../shared``."""
    env = os.environ.get("THOR2EXP_SHARED")
    return Path(env) if env else REPO.parent / "shared"


def require_shared(path: Path, what: str) -> Path:
    """``path`` if it exists; otherwise skip the test, or FAIL it on CI (``CI=true``), where the shared folder must
    be provided (set THOR2EXP_SHARED)."""
    if path.exists():
        return path
    msg = f"{what} not found at {path} (set THOR2EXP_SHARED to the shared folder)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture
def parity_dir() -> Path:
    """``<shared>/parity``: the THOR reference outputs on 8 primitive UW-IS frames (see its README)."""
    return require_shared(shared_dir() / "parity" / "expected_facts.json", "THOR parity set").parent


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
