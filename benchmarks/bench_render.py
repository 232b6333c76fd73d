"""Render throughput: synthetic views per second (one object, 800 x 600) and seconds per cluttered 1280 x 720 scene.

``python benchmarks/run.py render [--quick]``. The view figure renders *and writes* THOR's view sphere for the
procedural ``mug_red`` through the view-library writer with a 2-process pool (pool start-up included). The scene
figure generates complete frames (occlusion search, full-resolution render, sensor model, PNG + YAML writing) of
the default parameters at 1280 x 720, one level each of none / low / high.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.util import median_time, result


def render_views_per_second(obj=None, n_views: int = 144, workers: int = 2, width: int = 800, height: int = 600,
                            chunk_views: int = 24) -> dict:
    """Wall-clock views per second for ONE object (a ``thor2exp.render.ObjectSpec``) at width x height, rendering
    *and* writing the PNGs through ``render_view_library`` into a fresh temporary folder (pool start-up included).

    ``obj`` defaults to the procedural ``mug_red``. ``n_views`` is rounded up to whole 72-view azimuth rings
    (5° steps, polar rings from 10° upward). Returns ``{"views", "seconds", "views_per_second", "workers",
    "width", "height", "object"}``.
    """
    from thor2exp.render import ViewSphereParams, procedural_objects, render_view_library
    from thor2exp.render.mesh import write_textured_obj

    if obj is None:
        obj = next(o for o in procedural_objects(0) if o.name == "mug_red")
    rings = max(1, math.ceil(n_views / 72))
    if rings > 33:
        raise ValueError("render_views_per_second: n_views must be <= 2376")
    params = ViewSphereParams(width=width, height=height, polar_start_deg=10, polar_stop_deg=10 + 5 * (rings - 1))
    with tempfile.TemporaryDirectory(prefix="thor2exp_bench_") as tmp:
        if obj.path is None:  # write the mesh first so that only view rendering is timed
            obj = obj.with_path(write_textured_obj(obj.load(), Path(tmp) / "mesh" / obj.name))
        t0 = time.perf_counter()
        summary = render_view_library([obj], Path(tmp) / "lib", params, workers=workers, progress=False,
                                      chunk_views=chunk_views, start_method="spawn")
        dt = time.perf_counter() - t0
    return {"views": summary.rendered, "seconds": dt, "views_per_second": summary.rendered / dt,
            "workers": workers, "width": width, "height": height, "object": obj.name}


def run(quick: bool) -> list[dict]:
    from thor2exp.render import ViewSphereParams, procedural_objects, render_view_library
    from thor2exp.render.mesh import write_textured_obj
    from thor2exp.render.scenes import SceneParams, generate_scenes
    from thor2exp.render.sensor import SensorParams, apply_sensor

    rows = []
    objects = procedural_objects(0)
    mug = next(o for o in objects if o.name == "mug_red")
    v = render_views_per_second(mug, n_views=144 if quick else 432, workers=2, width=800, height=600)
    rows.append(result("views_per_second_800x600", v["views_per_second"], "views/s", target=">= 25 (2 cores)",
                       ok=v["views_per_second"] >= 25, views=v["views"], workers=2))
    # Load-independent companion figure: views per CPU-second of the same writer in this process (1 thread).
    # On a shared machine the wall-clock figure above depends on what else runs; 2 x this is the 2-core ceiling.
    with tempfile.TemporaryDirectory(prefix="thor2exp_bench_views_") as tmp:
        mug_file = mug.with_path(write_textured_obj(mug.load(), Path(tmp) / "mesh" / mug.name))
        vp = ViewSphereParams(polar_start_deg=10, polar_stop_deg=10 if quick else 25)
        c0 = time.process_time()
        lib = render_view_library([mug_file], Path(tmp) / "lib", vp, workers=1, threads_per_worker=1, progress=False)
        cpu = time.process_time() - c0
    rows.append(result("views_per_cpu_second_800x600", lib.rendered / cpu, "views/cpu-s",
                       target=">= 12.5 (x2 cores >= 25)", ok=lib.rendered / cpu >= 12.5, views=lib.rendered))

    frames = 1 if quick else 2
    per_level = {}
    total_frames, total_s, total_cpu, total_attempts = 0, 0.0, 0.0, 0
    for level, (env, cat) in zip((1, 2, 3), (("warehouse", "kitchen"), ("lounge", "food"), ("warehouse", "tools"))):
        params = dataclasses.replace(SceneParams(), environments=(env,), lights=(1,), levels=(level,),
                                     categories=(cat,), videos_per_condition=1, frames_per_video=frames)
        with tempfile.TemporaryDirectory(prefix="thor2exp_bench_scenes_") as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            s = generate_scenes(objects, Path(tmp) / "scenes", params, progress=False)
            dt = time.perf_counter() - t0
            total_cpu += time.process_time() - c0
        per_level[level] = dt / max(s.rendered, 1)
        total_frames += s.rendered
        total_s += dt
        total_attempts += s.attempts
    rows.append(result("seconds_per_scene_1280x720", total_s / max(total_frames, 1), "s/scene",
                       target="report (no target)", frames=total_frames,
                       attempts_per_scene=total_attempts / max(total_frames, 1)))
    rows.append(result("cpu_seconds_per_scene_1280x720", total_cpu / max(total_frames, 1), "cpu-s/scene"))
    for level, name in ((1, "none"), (2, "low"), (3, "high")):
        rows.append(result(f"seconds_per_scene_{name}", per_level[level], "s/scene"))

    z = np.random.default_rng(0).uniform(0.5, 2.0, size=(720, 1280))
    t = median_time(lambda: apply_sensor(z, SensorParams(), 0), repeat=3 if quick else 10, warmup=1)
    rows.append(result("sensor_model_1280x720", t * 1000, "ms"))
    return rows
