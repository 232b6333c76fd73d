"""Provenance written next to every run's results: resolved config, library versions, git commit."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

from .errors import disk_full_as_error

_PACKAGES = (
    "thor2exp", "numpy", "scipy", "torch", "lightning", "torchmetrics", "hydra-core", "omegaconf", "open3d-cpu",
    "kmapper", "colour-science", "gudhi", "persim", "scikit-learn", "opencv-python-headless", "wandb",
)


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit(repo: Path | None = None) -> dict[str, Any]:
    """HEAD commit and whether the work tree is dirty; ``{"commit": None}`` outside a git checkout."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain"], capture_output=True, text=True,
                               timeout=10, check=True).stdout.strip() != ""
        return {"commit": sha, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def save_png(fig: Any, path: str | Path, dpi: int = 100) -> Path:
    """Write a matplotlib figure to ``path`` as PNG through :func:`atomic_write_bytes` and close it. The PNG carries
    no software / time metadata, so the same figure gives the same bytes."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def atomic_write_bytes(path: Path, data: bytes, unchanged_ok: bool = False) -> bool:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace`` (no torn files on a crash).

    The file gets the mode a plain ``open`` gives (0666 minus the umask: 0644 typically), not ``mkstemp``'s
    private 0600. With
    ``unchanged_ok`` an existing file with identical bytes is left alone (its mtime too, which keeps input
    manifests and cache keys stable). Returns whether the file was written. A full disk raises
    :class:`~thor2exp.errors.DiskFullError` naming ``path``, and the temporary file is gone.
    """
    path = Path(path)
    if unchanged_ok and path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data:
        return False
    with disk_full_as_error(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = write_temp_beside(path, data)
        try:
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return True


def current_umask() -> int:
    """The process's umask, read without changing it where Linux shows it (``/proc/self/status``)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (briefly process-wide)
    os.umask(mask)
    return mask


def write_temp_beside(path: Path, data: bytes) -> Path:
    """Write ``data`` to a new hidden temporary file in ``path``'s folder (mode 0666 minus the umask, as a plain
    ``open`` gives) and return its path; the
    caller ``os.replace``-s it onto ``path`` (several at once for all-or-nothing groups of files). A full disk
    raises :class:`~thor2exp.errors.DiskFullError` naming ``path`` and leaves no temporary file."""
    path = Path(path)
    with disk_full_as_error(path):
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.chmod(tmp, 0o666 & ~current_umask())
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return Path(tmp)


def atomic_write_text(path: Path, text: str, unchanged_ok: bool = False) -> bool:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"), unchanged_ok=unchanged_ok)


def write_run_info(run_dir: Path, config: Mapping[str, Any] | Any, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``run_info.json`` (config, versions, git, command line, time) into ``run_dir``; returns its path."""
    from .config import to_plain

    config = to_plain(config)
    info = {
        "created": datetime.now(timezone.utc).isoformat(),
        "argv": sys.argv,
        "config": config,
        "versions": library_versions(),
        "git": git_commit(),
        "platform": platform.platform(),
    }
    if extra:
        info.update(extra)
    path = Path(run_dir) / "run_info.json"
    atomic_write_text(path, json.dumps(info, indent=2, sort_keys=True, default=str))
    return path
