"""``thor2-colornet``: build (or load from the cache) the Mapper colour network, summarise and draw it.

Config (``conf/colornet_app.yaml``): the ``colornet`` group (:class:`ColorNetworkParams` keys), ``cache_dir``
(artifacts go to ``<cache_dir>/<key>/``), ``plot`` (draw ``colornet.png``), ``workers`` (k-d tree threads; not
part of the key) and ``progress``. Writes ``run_info.json``, ``summary.json`` and ``colornet.png`` into the run
folder.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Mapping

from ..config import build_params, check_bool, check_folder_target, check_workers, to_plain, user_path
from ..runinfo import atomic_write_text, write_run_info
from .network import ColorNetwork, ColorNetworkParams, Progress, get_or_build, params_key

__all__ = ["ColornetAppConfig", "run_colornet"]


@dataclasses.dataclass(frozen=True)
class ColornetAppConfig:
    """``conf/colornet_app.yaml``, validated (:func:`thor2exp.config.build_params`; a misspelt key fails).

    ``cache_dir`` becomes absolute (relative = to the working folder); ``workers`` follows the shared rule
    (:func:`thor2exp.config.check_workers`); ``paths`` is the ``paths`` group, kept for the record."""

    cache_dir: str
    colornet: ColorNetworkParams = dataclasses.field(default_factory=ColorNetworkParams)
    plot: bool = True
    workers: int = 1
    progress: bool = True
    paths: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "cache_dir", user_path(self.cache_dir, "cache_dir"))
        object.__setattr__(self, "workers", check_workers(self.workers, "workers"))
        for k in ("plot", "progress"):
            check_bool(getattr(self, k), k)
        check_folder_target(self.cache_dir, "cache_dir")


def _progress_bars() -> tuple[Progress, Any]:
    from tqdm.auto import tqdm

    bars: dict[str, Any] = {}

    def update(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            unit = "cube" if stage == "cluster" else "colour"
            bar = bars[stage] = tqdm(total=total, desc=f"colornet {stage}", unit=unit, unit_scale=unit == "colour",
                                     leave=False)
        bar.update(done - bar.n)

    def close() -> None:
        for bar in bars.values():
            bar.close()

    return update, close


def run_colornet(cfg: Mapping[str, Any] | Any, run_dir: str | Path) -> dict[str, Any]:
    """Build or load the network of ``cfg.colornet``; write run_info.json, summary.json and the drawing.

    Returns the summary dict (also written to ``summary.json``).
    """
    plain = dict(to_plain(cfg))
    plain = {k: v for k, v in plain.items() if k != "hydra"}
    app = build_params(ColornetAppConfig, plain, "colornet_app")
    params, cache_dir, workers = app.colornet, app.cache_dir, app.workers
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    key = params_key(params)
    artifact = Path(cache_dir) / key
    cached = (artifact / "meta.json").is_file()

    progress, close = _progress_bars() if app.progress else (None, lambda: None)
    t0 = time.perf_counter()
    try:
        net: ColorNetwork = get_or_build(params, cache_dir, progress=progress, workers=workers)
    finally:
        close()
    seconds = time.perf_counter() - t0
    summary = dict(net.summary(), artifact=str(artifact), loaded_from_cache=cached, seconds=seconds)
    write_run_info(run_dir, plain, extra={"colornet_key": key, "colornet_artifact": str(artifact)})
    if app.plot:
        from .plot import draw_network

        summary["plot"] = str(draw_network(net, run_dir / "colornet.png"))
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2, sort_keys=True))
    print(f"colour network {key}: {net.n_regions} regions, {summary['n_edges']} edges "
          f"({summary['n_cyclic_edges']} cyclic), coverage {100 * net.coverage:.3f} % of 256^3, "
          f"{summary['n_sets']} membership sets, eps {net.eps:.3f}, "
          f"{'loaded' if cached else 'built'} in {seconds:.1f} s -> {artifact}")
    return summary
