"""Parameters from plain values and the prepare step of a descriptor stage: what the apps that only compute
descriptors (``thor2-prepare``, the crop stages) need, without Lightning (``thor2exp.data.datamodules`` re-exports
these names beside its DataModules)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from .. import cache as cache_mod
from ..cache import PrepareReport
from ..config import build_params

__all__ = ["check_strict", "colornet_dir", "colornet_params", "describe_params", "prepare_stage"]




def describe_params(describe: Mapping[str, Any] | Any | None):
    """``thor2exp.describe.DescribeParams`` from a plain mapping (the ``descriptor`` config), strictly."""
    from ..describe import DescribeParams

    return build_params(DescribeParams, describe, "descriptor")


def colornet_params(colornet: Mapping[str, Any] | Any | None):
    """``ColorNetworkParams`` from a plain mapping, or ``None`` when ``colornet`` is None / False."""
    if colornet is None or colornet is False:
        return None
    from ..color import ColorNetworkParams

    return build_params(ColorNetworkParams, {} if colornet is True else colornet, "colornet")


def colornet_dir(cache_dir: str | Path) -> Path:
    """Where the colour network of a descriptor cache lives: ``<cache_dir>/colornet``."""
    return Path(cache_dir) / "colornet"


def prepare_stage(stage: Any, cache_dir: str | Path, *, workers: int = 1, shard: str | None = None,
                  progress: bool = True, verify: str = "checksum", compute: bool = True) -> PrepareReport:
    """Build the stage's colour network (once, in this process, before any worker starts), then
    :func:`thor2exp.cache.prepare` the stage's entry."""
    if getattr(stage, "colornet", None) is not None:
        from ..color import get_or_build

        get_or_build(stage.colornet, stage.colornet_dir)
    report = cache_mod.prepare(stage, cache_dir, workers=workers, shard=shard, progress=progress, verify=verify,
                               compute=compute)
    check_strict(stage, report.path)
    return report


def check_strict(stage: Any, entry_path: str | Path) -> None:
    """With ``stage.strict``, an entry (new or reused) holding skips that strict mode raises for (corrupt inputs;
    for frame datasets also empty masks and unknown classes) is a :class:`~thor2exp.errors.DatasetError`
    naming the files. A lenient run may have cached them; strict must not silently reuse that entry."""
    from ..errors import DatasetError
    from .stages import describe_excluded, strict_violations

    bad = strict_violations(stage, entry_path)
    if not bad:
        return
    files = list(dict.fromkeys(str(x.get("file") or "?") for x in bad))
    shown = "; ".join(describe_excluded(x) for x in bad[:3]) + (f"; ... ({len(bad) - 3} more)" if len(bad) > 3 else "")
    raise DatasetError(files[0], f"strict=true, but the cache entry {entry_path} holds {len(bad)} skipped object(s) "
                                 f"from {len(files)} file(s) strict mode does not accept ({shown}). Fix or replace "
                                 f"those files (their units are then recomputed), or run with strict=false to "
                                 f"count and skip them")
