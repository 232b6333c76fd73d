"""The ``thor2-prepare`` app: pre-compute (cache) the descriptors of a dataset.

``thor2exp.cli.prepare`` (Hydra, ``config_name="prepare_app"``) calls :func:`run_prepare`; tests call it
in-process with a composed config. The config (``conf/prepare_app.yaml``) composes ``dataset``,
``descriptor``, ``colornet`` and ``hydra``, plus:

* ``cache_dir``: the descriptor cache folder (the colour network is cached in ``<cache_dir>/colornet``);
* ``workers``: worker processes (never part of the key); ``shard``: ``"i/n"`` or null;
* ``strict``: corrupt inputs raise instead of being counted (overrides ``dataset.strict``);
* ``colornet: null`` (or ``~colornet`` on the command line) computes TOPS only;
* ``verify``: how existing units are checked (``checksum`` | ``full`` | ``size`` | ``exists``);
* ``assemble_only``: compute nothing, only mark the entry complete when every shard has finished;
* ``progress``: show a progress bar;
* ``frames_per_unit``: frame datasets: frames per work unit (a longer video is split; null = one per video).

Example::

    thor2-prepare dataset=synthetic dataset.root=data/views cache_dir=outputs/cache workers=2
    thor2-prepare dataset=uwis dataset.root=/data/uwis shard=0/8 workers=2     # one task of an array job
    thor2-prepare dataset=uwis dataset.root=/data/uwis assemble_only=true     # after all shards
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Mapping

from ..color.network import ColorNetworkParams
from ..config import build_params, check_bool, check_folder_target, check_workers, to_plain, user_path
from ..describe import DescribeParams
from ..errors import ConfigError
from ..runinfo import atomic_write_text, write_run_info

__all__ = ["PrepareAppConfig", "run_prepare", "stage_from_config"]

#: skipped objects printed per reason (all of them go into prepare_summary.json)
SKIP_EXAMPLES = 3

_SYNTHETIC_TARGETS = ("synthetic", "thor2exp.data.synthetic.SyntheticLibrary")
_VERIFY = ("checksum", "full", "size", "exists")


@dataclasses.dataclass(frozen=True)
class PrepareAppConfig:
    """``conf/prepare_app.yaml``, validated before any work (a misspelt key fails naming itself).

    ``dataset`` is the composed ``dataset/`` group (its reader checks its own keys); ``dataset.root`` and
    ``cache_dir`` become absolute (relative = to the working folder); ``colornet: null`` = TOPS only;
    ``workers`` follows the shared rule (:func:`thor2exp.config.check_workers`)."""

    dataset: Mapping[str, Any]
    cache_dir: str
    descriptor: DescribeParams = dataclasses.field(default_factory=DescribeParams)
    colornet: ColorNetworkParams | None = None
    workers: int = 1
    shard: str | None = None
    strict: bool = False
    verify: str = "checksum"
    assemble_only: bool = False
    progress: bool = True
    frames_per_unit: int | None = 64
    paths: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.dataset, Mapping) or "_target_" not in self.dataset:
            raise ConfigError("dataset: missing; pick a dataset config, e.g. dataset=synthetic or "
                              "dataset=uwis")
        if isinstance(self.colornet, Mapping):  # build_params leaves `X | None` fields as given
            object.__setattr__(self, "colornet", build_params(ColorNetworkParams, self.colornet, "colornet"))
        dataset = dict(self.dataset)
        dataset["root"] = user_path(dataset.get("root"), "dataset.root")
        object.__setattr__(self, "dataset", dataset)
        object.__setattr__(self, "cache_dir", user_path(self.cache_dir, "cache_dir"))
        check_folder_target(self.cache_dir, "cache_dir")
        object.__setattr__(self, "workers", check_workers(self.workers, "workers"))
        for k in ("strict", "assemble_only", "progress"):
            check_bool(getattr(self, k), k)
        if self.verify not in _VERIFY:
            raise ConfigError(f"verify={self.verify!r}: must be one of {list(_VERIFY)}")
        fpu = self.frames_per_unit
        if fpu is not None and (isinstance(fpu, bool) or not isinstance(fpu, int) or fpu < 1):
            raise ConfigError(f"frames_per_unit={fpu!r}: must be an integer >= 1, or null")


def stage_from_config(dataset: Mapping[str, Any], descriptor: Mapping[str, Any] | DescribeParams | None,
                      colornet: Mapping[str, Any] | ColorNetworkParams | None, cache_dir: str | Path,
                      strict: bool = False, frames_per_unit: int | None = 64):
    """The cache stage for a dataset config: the synthetic view library -> ``SyntheticDescriptorStage``
    (all views, every flip), any frame dataset -> ``FrameDescriptorStage``."""
    from .preparing import colornet_dir, colornet_params, describe_params
    from .stages import FrameDescriptorStage, SyntheticDescriptorStage

    dataset = dict(to_plain(dataset) or {})
    if "_target_" not in dataset:
        raise ConfigError("dataset: missing `_target_`; pick a dataset config, e.g. dataset=synthetic or dataset=uwis")
    if dataset.get("root") in (None, "", "???"):
        raise ConfigError("dataset.root: set the path of the dataset, e.g. dataset.root=/data/uwis")
    describe = describe_params(descriptor)
    net = colornet_params(colornet)
    if dataset["_target_"] in _SYNTHETIC_TARGETS:
        extra = sorted(set(dataset) - {"_target_", "root", "require_complete", "check_files"})
        if extra:
            raise ConfigError(f"dataset (synthetic): unknown key(s) {extra}; allowed: root, require_complete, "
                              f"check_files")
        return SyntheticDescriptorStage(dataset["root"], describe, net, colornet_dir(cache_dir), strict=strict,
                                        require_complete=bool(dataset.get("require_complete", True)),
                                        check_files=bool(dataset.get("check_files", False)))
    return FrameDescriptorStage(dataset, describe, net, colornet_dir(cache_dir), strict=strict,
                                frames_per_unit=frames_per_unit)


def run_prepare(cfg: Any, run_dir: str | Path) -> dict[str, Any]:
    """Compute the descriptor cache entry of ``cfg.dataset``; print a summary; write ``run_info.json``.

    Returns the summary (also written to ``<run_dir>/prepare_summary.json``): the entries prepared (the
    colour network and the descriptor entry), descriptors, skipped objects by reason, seconds.
    """
    from .preparing import prepare_stage
    from .stages import excluded_objects, skip_examples

    t0 = time.perf_counter()
    c = dict(to_plain(cfg) or {})
    c.pop("hydra", None)
    for key in ("dataset", "cache_dir"):
        if c.get(key) in (None, "", "???"):
            raise ConfigError(f"prepare_app.{key}: required (e.g. {key}=...)")
    app = build_params(PrepareAppConfig, c, "prepare_app")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stage = stage_from_config(app.dataset, app.descriptor, app.colornet, app.cache_dir, strict=app.strict,
                              frames_per_unit=app.frames_per_unit)
    report = prepare_stage(stage, app.cache_dir, workers=app.workers, shard=app.shard, progress=app.progress,
                           verify=app.verify, compute=not app.assemble_only)
    entries = [{"stage": report.stage, "key": report.key, "path": str(report.path), "complete": report.complete}]
    if getattr(stage, "colornet", None) is not None:
        from ..color.network import params_key

        key = params_key(stage.colornet)
        entries.insert(0, {"stage": "colornet", "key": key, "path": str(Path(stage.colornet_dir) / key),
                           "complete": True})
    excluded = excluded_objects(report.path)
    summary = {
        "entries": entries,
        "descriptors": report.n_records,
        "skipped": report.skips.total,
        "skipped_by_reason": dict(sorted(report.skips.by_reason.items())),
        "skipped_examples": skip_examples(excluded, SKIP_EXAMPLES),
        "skipped_objects": excluded,
        "units": {"total": report.units_total, "computed": report.units_computed, "reused": report.units_reused,
                  "rebuilt": report.units_rebuilt, "inputs_changed": report.units_stale,
                  "missing": report.units_missing},
        "inputs_changed": dict(report.stale),
        "complete": report.complete,
        "shard": list(report.shard) if report.shard else None,
        "seconds": round(time.perf_counter() - t0, 3),
        "run_dir": str(run_dir),
    }
    print(_format_summary(summary), flush=True)
    atomic_write_text(run_dir / "prepare_summary.json", json.dumps(summary, indent=2, sort_keys=True))
    write_run_info(run_dir, c, extra={"prepare": report.to_dict()})
    return summary


def _format_summary(s: Mapping[str, Any]) -> str:
    from .stages import describe_excluded

    rows: list[tuple[str, str]] = []
    for e in s["entries"]:
        state = "complete" if e["complete"] else "INCOMPLETE (other shards pending)"
        rows.append(("entry", f"{e['stage']}/{e['key']}  {state}"))
        rows.append(("", e["path"]))
    u = s["units"]
    rows.append(("units", f"{u['total']} (computed {u['computed']}, reused {u['reused']}, rebuilt {u['rebuilt']}, "
                          f"inputs changed {u['inputs_changed']}, missing {u['missing']})"))
    for unit, why in list(s.get("inputs_changed", {}).items())[:SKIP_EXAMPLES]:
        rows.append(("", f"recomputed {unit}: {why}"))
    rows.append(("descriptors", str(s["descriptors"])))
    reasons = ", ".join(f"{r}={n}" for r, n in s["skipped_by_reason"].items()) or "none"
    rows.append(("skipped", f"{s['skipped']} ({reasons})"))
    for reason, examples in s.get("skipped_examples", {}).items():
        n = s["skipped_by_reason"].get(reason, len(examples))
        rows.append(("", f"{reason} ({n}), e.g.:"))
        for x in examples:
            rows.append(("", f"  {describe_excluded(x)}"))
    if s.get("skipped_objects"):
        rows.append(("", "every skipped object: skipped_objects in prepare_summary.json"))
    if s.get("run_dir"):
        rows.append(("run folder", s["run_dir"]))
    rows.append(("seconds", f"{s['seconds']:.1f}"))
    return "thor2-prepare summary\n" + "\n".join(f"  {k:<12} {v}" for k, v in rows)
