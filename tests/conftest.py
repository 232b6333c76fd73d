"""Shared fixtures. Tests are hermetic: no network, outputs under tmp_path, data fabricated by the tests.

The real scanned meshes live in the shared assets folder beside the checkout (``<repo>/../shared``); set
``THOR2EXP_SHARED`` to use another copy. Tests that need them skip where it is absent, except when
``THOR2EXP_REQUIRE_SHARED=1`` or ``CI=true`` (``.ci/run`` sets the former): there a missing folder fails them, so
CI never passes with the real-mesh tests silently skipped.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SHARED = REPO.parent / "shared"


def shared_dir() -> Path:
    """The shared folder (meshes, the THOR parity set): ``$THOR2EXP_SHARED`` when set, else ``<repo>/../shared``."""
    env = os.environ.get("THOR2EXP_SHARED", "").strip()
    return Path(env).expanduser() if env else DEFAULT_SHARED


def shared_required() -> bool:
    """True where missing shared assets must fail the tests that need them instead of skipping them."""
    truthy = ("1", "true", "yes")
    return (os.environ.get("THOR2EXP_REQUIRE_SHARED", "").strip().lower() in truthy
            or os.environ.get("CI", "").strip().lower() in truthy)


def missing_shared(path: Path, what: str) -> None:
    """Skip the running test because ``what`` is not at ``path``, or fail it where :func:`shared_required`."""
    msg = f"{what} not found at {path}; set THOR2EXP_SHARED to the shared folder (default: {DEFAULT_SHARED})"
    if shared_required():
        pytest.fail(msg + " (required here: THOR2EXP_REQUIRE_SHARED / CI is set)", pytrace=False)
    pytest.skip(msg)


def require_shared(path: Path, what: str) -> Path:
    """``path`` if it exists; otherwise :func:`missing_shared`."""
    if not path.exists():
        missing_shared(path, what)
    return path


SHARED_MESHES = shared_dir() / "assets" / "meshes"


@pytest.fixture
def parity_dir() -> Path:
    """``<shared>/parity``: the THOR reference outputs on 8 primitive UW-IS frames (see its README)."""
    return require_shared(shared_dir() / "parity" / "expected_facts.json", "THOR parity set").parent


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def shared_meshes() -> Path:
    """The real scanned textured meshes (``<shared>/assets/meshes/*/textured.obj``); skip, or fail under CI, when
    absent."""
    if not any(SHARED_MESHES.glob("*/textured.obj")):
        missing_shared(SHARED_MESHES, "shared meshes")
    return SHARED_MESHES


@pytest.fixture(autouse=True)
def _hermetic_env(monkeypatch, tmp_path):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("THOR2EXP_OUTPUTS", str(tmp_path / "outputs"))
    yield


@pytest.fixture(scope="session")
def small_colornet(tmp_path_factory):
    """The small (8^3) test colour network, built once per test session (thor2exp.testing.color.small_network)."""
    from thor2exp.testing.color import small_network

    return small_network(tmp_path_factory.mktemp("small_colornet"))
