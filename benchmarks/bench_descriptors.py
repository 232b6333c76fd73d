"""Frame -> descriptors speed: one typical object, a whole 6-object frame, filters, and persim for comparison.

* ``object``: view normalisation + TOPS + TOPS2 (``align_object`` + ``compute_descriptors`` with a colour network)
  for a typical object of ~5,000 points (the demo frame's object closest to that size), single thread,
  target <= 5 ms median; with its parts (VN + final transforms, of which the convex hull; TOPS + TOPS2).
* ``frame``: a synthetic 1280 x 720 frame with six boxes / cylinders at 0.8-1.5 m
  (``thor2exp.testing.geometry.demo_frame``: analytic ray casting, 0.5 mm depth noise, millimetre depth),
  images -> clouds (filters) -> descriptors (TOPS + TOPS2) -> view facts, by a warm
  :class:`~thor2exp.describer.FrameDescriber` with 2 worker processes (the objects of the frame shared between
  them; results checked equal to ``describe_frame``), target <= 60 ms. ``cpu_ms_main`` is the calling process's
  CPU only. Also reported, no target: ``describe_frame`` in one process (one thread, and objects on 2 threads),
  a per-stage breakdown (the stages timed separately on the same objects, one thread), and the describer with
  ``facts.face_labels=always`` (KNN-30 normals and face labels for every object, as THOR computes them; the
  default computes them only when the flow rule consults them, same decision). The per-object work stays
  single-threaded inside (BLAS, OpenCV and Open3D limited to 1).
* ``persim``: the same slices' diagrams rasterised by persim (``ImageGrid(backend="persim")``) vs the
  descriptors engineer's table-driven images; reports the speed-up (the images must be equal).
* ``radius``: the exact radius outlier filter (220 @ 5 cm) vs Open3D's ``remove_radius_outlier`` and vs a
  cKDTree ball count on the same voxel-down-sampled objects (masks must be equal).

* ``realistic frames``: cluttered 1280 x 720 scenes rendered by the project's scene generator
  (``benchmarks/frames.py``; generated once and cached under ``$THOR2EXP_OUTPUTS/bench_frames``): 36 frames of the
  procedural objects (every occlusion level and category, both environments) and 72 frames of the real scanned
  meshes of ``../shared/assets/meshes`` (skipped when absent); ``--quick``: 6 frames of each. Through the public
  API, per frame: reading (``UWISReader.load``; also with one decoding thread, and with every PNG decoded by
  OpenCV, as before the fast PNG path of ``thor2exp.data.pngdecode``), describing the evaluated instances in one
  process (``describe_frame``), on a pool of 2 (``FrameDescriber(workers=2, policy="pool")``) and with the default
  measured policy (``policy="auto"``), and the pipelined dataset pass (``FrameDescriber.describe_reader``) as wall
  time per frame: with 2 workers (whole frames read and described in the workers; also with ``pixels=False``, the
  frames' image arrays not sent back), with ``policy="local"`` and with ``workers=1`` (a thread reads ahead while
  the calling process describes); each describer first runs a 2-frame pass that starts its pool (``warmup_s``;
  once per describer), so the timed pass shows what a frame costs in a long dataset pass; every pass's results
  are checked equal to ``describe_frame``'s. Medians and 95th percentiles over the frames (each frame the fastest of its passes: 2 passes, 1 with ``--quick``), the
  process's CPU time beside them and the 1-minute load average on every row. Targets (issue 10, 2 quiet cores):
  read <= 15 ms median, describe <= 25 ms median / <= 60 ms p95, pass <= 35 ms per frame, and the default
  describer never slower than one process.

Each median is a wall-clock time; ``cpu_ms`` beside it is this process's CPU time, which is the better
figure when other jobs share the machine. ``python benchmarks/run.py descriptors [--quick]``.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one core (the benchmark process only; the library reads no env)

import statistics
import tempfile
import time

import numpy as np

from benchmarks.util import peak_rss_mb, result


def _median(fn, repeat: int, warmup: int = 2) -> tuple[float, float]:
    """(median wall seconds, median process-CPU seconds) of fn() over ``repeat`` calls."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _palette():
    from thor2exp.testing.color import small_network

    with tempfile.TemporaryDirectory() as tmp:
        return small_network(tmp)


def run(quick: bool = False) -> list[dict]:
    import cv2
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    o3d.utility.set_max_threads(1)  # Open3D's KNN would otherwise use every core (it ignores OMP_NUM_THREADS here)

    from thor2exp.camera import Intrinsics
    from thor2exp.config import build_params
    from thor2exp.describe import DescribeParams, canonical_order, describe_frame
    from thor2exp.descriptors import (
        ImageGrid,
        compute_descriptors,
        persistence_images,
        slice_cloud,
        slice_diagrams,
    )
    from thor2exp.geometry import align_object, instance_boxes, obb_axes, object_cloud, view_facts
    from thor2exp.testing.geometry import demo_frame

    rep = 5 if quick else 25
    rows: list[dict] = []
    K = Intrinsics.uwis()
    rgb, depth, labels, _ = demo_frame(0, K, noise_m=0.0005)
    palette = _palette()
    params = DescribeParams()
    boxes = instance_boxes(labels)
    clouds = {k: canonical_order(object_cloud(rgb, depth, labels, k, K, params.cloud, box=boxes[k]))
              for k in sorted(boxes)}
    sizes = {k: len(c) for k, c in clouds.items()}

    # -- one typical object: VN + TOPS + TOPS2 --------------------------------------------------------------
    k5 = min(sizes, key=lambda k: abs(sizes[k] - 5000))
    cloud = clouds[k5]

    def one_object():
        a = align_object(cloud, params.view)
        return compute_descriptors(a.points, a.colors, palette, params.descriptors, test_time=True)

    wall, cpu = _median(one_object, rep * 2)
    rows.append(result("object: VN + TOPS + TOPS2", wall * 1e3, "ms", target="<= 5 ms", ok=wall <= 0.005,
                       cpu_ms=round(cpu * 1e3, 3), points=len(cloud), n_c=int(palette.n_regions)))
    a5 = align_object(cloud, params.view)
    for name, fn in (("object: of which VN + final transforms", lambda: align_object(cloud, params.view)),
                     ("object: of which convex hull (OBB)", lambda: obb_axes(cloud.points)),
                     ("object: of which TOPS + TOPS2", lambda: compute_descriptors(
                         a5.points, a5.colors, palette, params.descriptors, test_time=True))):
        wall, cpu = _median(fn, rep * 2)
        rows.append(result(name, wall * 1e3, "ms", cpu_ms=round(cpu * 1e3, 3)))

    # -- whole frame --------------------------------------------------------------------------------------
    from thor2exp.describer import FrameDescriber

    ref = describe_frame(rgb, depth, labels, K, params, palette=palette)

    def same_as_ref(res) -> bool:
        return len(res.objects) == len(ref.objects) and len(res.skipped) == len(ref.skipped) and all(
            np.array_equal(a.images, b.images) and np.array_equal(a.embeddings, b.embeddings) and a.view == b.view
            for a, b in zip(res.objects, ref.objects))

    with FrameDescriber(params, palette, workers=2) as describer:
        same = same_as_ref(describer(rgb, depth, labels, K))
        wall, cpu = _median(lambda: describer(rgb, depth, labels, K), rep, warmup=2)
    rows.append(result("frame: 6 objects 1280x720, images -> TOPS/TOPS2 + view facts (FrameDescriber, 2 workers)",
                       wall * 1e3, "ms", target="<= 60 ms", ok=wall <= 0.060 and same, cpu_ms_main=round(cpu * 1e3, 3),
                       objects=len(ref.objects), skipped=len(ref.skipped), points=int(sum(sizes.values())),
                       same_as_describe_frame=bool(same)))
    wall, cpu = _median(lambda: describe_frame(rgb, depth, labels, K, params, palette=palette), rep, warmup=1)
    rows.append(result("frame, one process (describe_frame)", wall * 1e3, "ms", cpu_ms=round(cpu * 1e3, 3)))
    wall, cpu = _median(lambda: describe_frame(rgb, depth, labels, K, params, palette=palette, threads=2), rep,
                        warmup=1)
    rows.append(result("frame, one process, objects on 2 threads (describe_frame threads=2)", wall * 1e3, "ms",
                       cpu_ms=round(cpu * 1e3, 3)))

    always = build_params(DescribeParams, {"facts": {"face_labels": "always"}})
    with FrameDescriber(always, palette, workers=2) as describer:
        wall, cpu = _median(lambda: describer(rgb, depth, labels, K), rep, warmup=1)
    rows.append(result("frame, face labels for every object (facts.face_labels=always, FrameDescriber, 2 workers)",
                       wall * 1e3, "ms", cpu_ms_main=round(cpu * 1e3, 3)))

    # per-stage breakdown over the six objects (same work as describe_frame, timed stage by stage)
    aligned = {k: align_object(c, params.view) for k, c in clouds.items()}
    descs = {k: compute_descriptors(a.points, a.colors, palette, params.descriptors, True) for k, a in aligned.items()}
    stages = {
        "clouds (contour, boundary, back-projection, voxel, radius filter)":
            lambda: [object_cloud(rgb, depth, labels, k, K, params.cloud, box=boxes[k], validate=False)
                     for k in boxes],
        "view normalisation + final transforms": lambda: [align_object(c, params.view) for c in clouds.values()],
        "TOPS + TOPS2": lambda: [compute_descriptors(a.points, a.colors, palette, params.descriptors, True)
                                 for a in aligned.values()],
        "view facts (areas, rules; KNN-30 normals only when the flow rule runs)":
            lambda: [view_facts(a.flat, descs[k].n_layers, a.need_to_flip, params.facts, a.flip_counts)
                     for k, a in aligned.items()],
    }
    for name, fn in stages.items():
        wall, cpu = _median(fn, max(3, rep // 2), warmup=1)
        rows.append(result(f"frame stage: {name}", wall * 1e3, "ms", cpu_ms=round(cpu * 1e3, 3)))

    # -- persim vs table-driven images, on the same slices' diagrams ------------------------------------------------
    a = aligned[k5]
    diagrams = slice_diagrams(slice_cloud(a.points, params.descriptors.slices), params.descriptors.diagrams, True)
    table_g, persim_g = ImageGrid(), ImageGrid(backend="persim")
    t_table, _ = _median(lambda: persistence_images(diagrams, table_g), rep * 4)
    t_persim, _ = _median(lambda: persistence_images(diagrams, persim_g), max(3, rep // 5), 1)
    same = np.allclose(persistence_images(diagrams, table_g), persistence_images(diagrams, persim_g),
                       rtol=0, atol=1e-12)
    n_pairs = int(sum(len(dg) for dg in diagrams))
    rows.append(result("persistence images of one object: persim", t_persim * 1e3, "ms", slices=len(diagrams),
                       pairs=n_pairs))
    rows.append(result("persistence images of one object: table-driven", t_table * 1e3, "ms"))
    rows.append(result("persistence images: speed-up of table over persim", t_persim / t_table, "x",
                       target="equal images", ok=bool(same)))

    # -- radius outlier filter ------------------------------------------------------------------------------------
    from scipy.spatial import cKDTree

    from thor2exp.geometry import radius_outlier_mask, voxel_down_sample

    blacks = []
    for k in sorted(boxes):
        m = labels == k
        rr, cc = np.nonzero(m & (depth > 0))
        pts = K.backproject(rr, cc, depth[rr, cc])
        blacks.append(voxel_down_sample(pts, 0.003)[0])
    exact = True
    for p in blacks:
        _, ind = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).remove_radius_outlier(220, 0.05)
        ref = np.zeros(len(p), bool)
        ref[np.asarray(ind, dtype=np.int64)] = True
        exact &= bool(np.array_equal(ref, radius_outlier_mask(p, 220, 0.05)))
    t_mine, _ = _median(lambda: [radius_outlier_mask(p, 220, 0.05) for p in blacks], rep, 1)
    t_o3d, _ = _median(lambda: [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).remove_radius_outlier(220, 0.05)
                                for p in blacks], max(3, rep // 5), 1)
    t_kd, _ = _median(lambda: [cKDTree(p).query_ball_point(p, 0.05, return_length=True, workers=1) for p in blacks],
                      max(3, rep // 5), 1)
    n = sum(len(p) for p in blacks)
    rows.append(result("radius filter (6 objects): this implementation", t_mine * 1e3, "ms", points=n,
                       target="== Open3D masks", ok=exact))
    rows.append(result("radius filter (6 objects): Open3D remove_radius_outlier", t_o3d * 1e3, "ms"))
    rows.append(result("radius filter (6 objects): cKDTree ball counts", t_kd * 1e3, "ms"))
    rows.append(result("radius filter: speed-up over Open3D", t_o3d / t_mine, "x"))
    rows.extend(realistic_frame_rows(quick, palette))
    rows.append(result("peak RSS", peak_rss_mb(), "MiB"))
    try:
        rows.append(result("load average (1 min) at the end", os.getloadavg()[0], "",
                           target="other jobs on the machine"))
    except OSError:
        pass
    return rows


def _load() -> float:
    """The 1-minute load average now (other jobs on the machine make every wall time here longer)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return float("nan")


def _stats(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms, dtype=np.float64)
    return float(np.median(a)), float(np.percentile(a, 95))


def _per_frame(fn, frames, passes: int) -> tuple[list[float], list[float]]:
    """(wall ms, process-CPU ms) per frame of fn(frame), the fastest of ``passes`` passes."""
    wall = [np.inf] * len(frames)
    cpu = [np.inf] * len(frames)
    for _ in range(passes):
        for i, f in enumerate(frames):
            t0, c0 = time.perf_counter(), time.process_time()
            fn(f)
            wall[i] = min(wall[i], (time.perf_counter() - t0) * 1e3)
            cpu[i] = min(cpu[i], (time.process_time() - c0) * 1e3)
    return wall, cpu


def _same_results(a, b) -> bool:
    # views compared by repr: a NaN flow (THOR's compat flow today) never equals itself
    return len(a.objects) == len(b.objects) and [k for k, _ in a.skipped] == [k for k, _ in b.skipped] and all(
        x.instance_id == y.instance_id and np.array_equal(x.images, y.images) and repr(x.view) == repr(y.view)
        and (x.embeddings is None and y.embeddings is None or np.array_equal(x.embeddings, y.embeddings))
        for x, y in zip(a.objects, b.objects))


def realistic_frame_rows(quick: bool, palette) -> list[dict]:
    """Read / describe / pipelined-pass rows on the cached realistic frame sets (module docstring)."""
    from benchmarks.frames import frame_set
    from thor2exp.data import UWISReader, imageio
    from thor2exp.describe import DescribeParams, describe_frame
    from thor2exp.describer import FrameDescriber

    params = DescribeParams()
    passes = 1 if quick else 2
    rows: list[dict] = []
    for kind, label in (("procedural", "procedural objects"), ("meshes", "real scanned meshes")):
        root = frame_set(kind, quick=quick)
        if root is None:
            rows.append(result(f"realistic frames ({label}): skipped, ../shared/assets/meshes absent", 0, ""))
            continue
        reader = UWISReader(root)
        ids = reader.frame_ids()
        frames = [reader.load(fid) for fid in ids]
        n_obj = float(np.mean([len(f.instances) for f in frames]))
        levels = sorted({f.tags["occlusion"] for f in frames})
        tag = f"{len(frames)} {label} frames"

        wall, cpu = _per_frame(lambda f: reader.load(f.frame_id), frames, passes)
        med, p95 = _stats(wall)
        rows.append(result(f"{tag}: read (UWISReader.load)", med, "ms", target="<= 15 ms median", ok=med <= 15,
                           p95_ms=round(p95, 2), cpu_ms=round(float(np.median(cpu)), 2), occlusion=levels,
                           objects_per_frame=round(n_obj, 2), load_1min=_load()))
        serial = UWISReader(root, decode_threads=1)
        wall, cpu = _per_frame(lambda f: serial.load(f.frame_id), frames, passes)
        med, p95 = _stats(wall)
        rows.append(result(f"{tag}: read, one thread (decode_threads=1)", med, "ms", p95_ms=round(p95, 2),
                           cpu_ms=round(float(np.median(cpu)), 2), load_1min=_load()))
        fast_png = imageio._fast_png
        imageio._fast_png = lambda path: None  # every PNG by OpenCV, as before the fast PNG path
        try:
            wall, cpu = _per_frame(lambda f: reader.load(f.frame_id), frames, passes)
        finally:
            imageio._fast_png = fast_png
        med, p95 = _stats(wall)
        rows.append(result(f"{tag}: read, every PNG by OpenCV (no fast PNG path; for comparison)", med, "ms",
                           p95_ms=round(p95, 2), cpu_ms=round(float(np.median(cpu)), 2), load_1min=_load()))

        def one(f):
            return describe_frame(f.rgb, f.depth_m, f.labels, f.intrinsics, params, palette, sorted(f.instances))

        refs = [one(f) for f in frames]
        wall, cpu = _per_frame(one, frames, passes)
        one_med, one_p95 = _stats(wall)
        rows.append(result(f"{tag}: describe, one process (describe_frame)", one_med, "ms",
                           target="<= 25 ms median, <= 60 ms p95", ok=one_med <= 25 and one_p95 <= 60,
                           p95_ms=round(one_p95, 2), cpu_ms=round(float(np.median(cpu)), 2),
                           cpu_p95_ms=round(float(np.percentile(cpu, 95)), 2), load_1min=_load()))
        same = True
        for policy in ("pool", "auto"):
            with FrameDescriber(params, palette, workers=2, policy=policy) as d:
                outs = {}

                def pooled(f):
                    outs[f.frame_id] = d(f.rgb, f.depth_m, f.labels, f.intrinsics, sorted(f.instances))

                wall, cpu = _per_frame(pooled, frames, passes)
                same &= all(_same_results(outs[f.frame_id], r) for f, r in zip(frames, refs))
                counts = d.mode_counts
            med, p95 = _stats(wall)
            if policy == "pool":
                pool_med = med
                rows.append(result(f"{tag}: describe, pool of 2 (FrameDescriber workers=2, policy=pool)", med, "ms",
                                   p95_ms=round(p95, 2), cpu_ms_main=round(float(np.median(cpu)), 2),
                                   same_as_describe_frame=bool(same), load_1min=_load()))
            else:
                best = min(one_med, pool_med)
                rows.append(result(f"{tag}: describe, FrameDescriber workers=2 (default policy=auto)", med, "ms",
                                   target="<= 1.1 x min(one process, pool)", ok=med <= 1.1 * best and same,
                                   p95_ms=round(p95, 2), frames_pool=counts["pool"], frames_local=counts["local"],
                                   same_as_describe_frame=bool(same), load_1min=_load()))
        for workers, policy, pixels in ((2, "auto", True), (2, "auto", False), (2, "local", True), (1, "auto", True)):
            with FrameDescriber(params, palette, workers=workers, policy=policy) as d:
                # A short first pass starts the pool (worker processes, imports, stencils: once per describer,
                # reported as warmup_s) so that the timed pass shows the per-frame cost of a long dataset pass.
                t0 = time.perf_counter()
                for _ in d.describe_reader(UWISReader(root), frame_ids=ids[:2]):
                    pass
                warm = time.perf_counter() - t0
                t0, c0 = time.perf_counter(), time.process_time()
                got = [item.result for item in d.describe_reader(UWISReader(root), pixels=pixels)]
                n = len(got)
                per = (time.perf_counter() - t0) * 1e3 / max(n, 1)
                cpu = (time.process_time() - c0) * 1e3 / max(n, 1)
            same = n == len(refs) and all(_same_results(a, b) for a, b in zip(got, refs))
            how = {(2, "auto", True): "workers=2: frames read and described in the workers",
                   (2, "auto", False): "workers=2, pixels=False: results and frame metadata only",
                   (2, "local", True): "workers=2, policy=local: read on a thread, described here",
                   (1, "auto", True): "workers=1: read on a thread, described here"}[(workers, policy, pixels)]
            main = workers == 2 and policy == "auto"
            rows.append(result(f"{tag}: dataset pass, read + describe pipelined (describe_reader, {how})",
                               per, "ms/frame", target="<= 35 ms per frame" if main else "same results",
                               ok=(per <= 35 and same) if main else same, frames=n, cpu_ms_main=round(cpu, 2),
                               warmup_s=round(warm, 2),
                               same_as_describe_frame=bool(same), load_1min=_load()))
    return rows
