"""FrameDescriber (persistent process pool) and the frame windows it ships: bit-identical to describe_frame."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from thor2exp.camera import Intrinsics
from thor2exp.config import build_params
from thor2exp.describe import DescribeParams, describe_frame
from thor2exp.describer import DescriberError, FrameDescriber
from thor2exp.errors import DatasetError, EmptyMask, NoValidDepth
from thor2exp.geometry import FrameWindow, instance_boxes, object_cloud, object_window, window_cloud
from thor2exp.geometry.checks import FrameInputError
from thor2exp.testing.geometry import demo_frame

K = Intrinsics.uwis()
COMPAT = build_params(DescribeParams, {"cloud": {"boundary_compat": True}})


def _frames():
    """The demo frame (object 1 cut by the left border) and copies shifted so objects touch every border."""
    rgb, depth, labels, _ = demo_frame(1, K, noise_m=0.0005)
    depth = depth.copy()
    depth[::29, ::31] = np.nan  # holes
    out = [("demo", rgb, depth, labels)]
    boxes = instance_boxes(labels)
    # top-left: move the frame up / left so that instance 2 starts at row 0 and instance 1 still at col 0
    dr = boxes[2][0]
    out.append(("top", np.roll(rgb, -dr, axis=0), np.roll(depth, -dr, axis=0), np.roll(labels, -dr, axis=0)))
    # bottom-right: flip, so the left-cut object is cut by the right border and the top row becomes the bottom
    out.append(("flipped", rgb[::-1, ::-1].copy(), depth[::-1, ::-1].copy(), labels[::-1, ::-1].copy()))
    return out


FRAMES = _frames()


def _same(a, b) -> None:
    assert [d.instance_id for d in a.objects] == [d.instance_id for d in b.objects]
    for x, y in zip(a.objects, b.objects):
        assert np.array_equal(x.images, y.images)
        assert (x.embeddings is None) == (y.embeddings is None)
        if x.embeddings is not None:
            assert np.array_equal(x.embeddings, y.embeddings)
        assert (x.n_layers, x.need_to_flip, x.view) == (y.n_layers, y.need_to_flip, y.view)
        assert not x.images.flags.writeable and not y.images.flags.writeable
    assert [(k, type(s), str(s)) for k, s in a.skipped] == [(k, type(s), str(s)) for k, s in b.skipped]


@pytest.mark.parametrize("compat", [False, True])
@pytest.mark.parametrize("name", [f[0] for f in FRAMES])
def test_window_cloud_equals_full_frame_cloud(name, compat):
    _, rgb, depth, labels = next(f for f in FRAMES if f[0] == name)
    params = (COMPAT if compat else DescribeParams()).cloud
    boxes = instance_boxes(labels)
    touched = set()
    for k, box in boxes.items():
        w = object_window(rgb, depth, labels, box, compat)
        h_w, w_w = w.labels.shape
        assert w.frame_shape == labels.shape
        if not (compat and (box[0] == 0 or box[2] == 0)):
            assert h_w <= box[1] - box[0] + 2 and w_w <= box[3] - box[2] + 2  # a window, not the frame
        touched |= {s for s, hit in (("top", box[0] == 0), ("left", box[2] == 0),
                                     ("bottom", box[1] == labels.shape[0]), ("right", box[3] == labels.shape[1]))
                    if hit}
        try:
            full = object_cloud(rgb, depth, labels, k, K, params, box=box)
        except Exception as e:  # the window must fail the same way
            with pytest.raises(type(e)):
                window_cloud(w, k, K, params)
            continue
        win = window_cloud(w, k, K, params)
        for a, b in ((full.points, win.points), (full.colors, win.colors), (full.boundary, win.boundary)):
            assert np.array_equal(a, b)
        assert win.boundary.any() == full.boundary.any()
    if name == "top":
        assert {"top", "left"} <= touched
    if name == "flipped":
        assert {"right"} <= touched


def test_frame_window_validation():
    rgb, depth, labels = FRAMES[0][1:]
    with pytest.raises(FrameInputError, match="origin"):
        FrameWindow(rgb[:10, :10], depth[:10, :10], labels[:10, :10], (715, 0), labels.shape, (0, 5, 0, 5))
    with pytest.raises(FrameInputError, match="box"):
        FrameWindow(rgb[:10, :10], depth[:10, :10], labels[:10, :10], (0, 0), labels.shape, (0, 11, 0, 5))
    with pytest.raises(FrameInputError, match="depth_m"):
        FrameWindow(rgb[:10, :10], depth[:9, :10], labels[:10, :10], (0, 0), labels.shape, (0, 5, 0, 5))
    w = object_window(rgb, depth, labels, instance_boxes(labels)[3])
    with pytest.raises(FrameInputError, match="intrinsics"):
        window_cloud(w, 3, Intrinsics.ocid_default(), DescribeParams().cloud)


@pytest.fixture(scope="module")
def palette(tmp_path_factory):
    from thor2exp.testing.color import small_network

    return small_network(tmp_path_factory.mktemp("palette"))


@pytest.fixture(scope="module")
def describer(palette):
    with FrameDescriber(DescribeParams(), palette, workers=2, policy="pool") as d:
        yield d


def test_pool_equals_describe_frame(describer, palette):
    for _, rgb, depth, labels in FRAMES:
        _same(describer(rgb, depth, labels, K), describe_frame(rgb, depth, labels, K, DescribeParams(), palette))
    # twice in a row on the same pool: no state carried between frames
    rgb, depth, labels = FRAMES[1][1:]
    _same(describer(rgb, depth, labels, K), describer(rgb, depth, labels, K))


def test_pool_equals_describe_frame_compat():
    with FrameDescriber(COMPAT, None, workers=2, policy="pool") as d:
        for _, rgb, depth, labels in FRAMES:
            _same(d(rgb, depth, labels, K), describe_frame(rgb, depth, labels, K, COMPAT))
        assert d.mode_counts == {"pool": len(FRAMES), "local": 0}


def test_pool_typed_skips_and_ids(describer, palette):
    rgb, depth, labels = (a.copy() for a in FRAMES[0][1:])
    depth[labels == 4] = np.nan  # no valid depth
    res = describer(rgb, depth, labels, K, instance_ids=[4, 2, 9])
    assert [d.instance_id for d in res.objects] == [2]
    kinds = {k: type(s) for k, s in res.skipped}
    assert kinds == {4: NoValidDepth, 9: EmptyMask}
    assert res.skipped[0][1].context["instance_id"] == 4  # the context survives the trip from the worker
    _same(res, describe_frame(rgb, depth, labels, K, DescribeParams(), palette, instance_ids=[4, 2, 9]))
    with pytest.raises(FrameInputError, match="instance_ids"):
        describer(rgb, depth, labels, K, instance_ids=[0])
    with pytest.raises(FrameInputError, match="intrinsics"):
        describer(rgb, depth, labels, Intrinsics.ocid_default())


def test_single_worker_is_describe_frame(palette):
    rgb, depth, labels = FRAMES[0][1:]
    with FrameDescriber(DescribeParams(), palette) as d:
        assert d._pool is None
        _same(d(rgb, depth, labels, K), describe_frame(rgb, depth, labels, K, DescribeParams(), palette))
    with pytest.raises(DescriberError, match="closed"):
        d(rgb, depth, labels, K)


@pytest.mark.parametrize("kwargs", [{"workers": 0}, {"workers": True}, {"start_method": "threads"},
                                    {"policy": "fastest"}])
def test_describer_arguments(kwargs):
    with pytest.raises(FrameInputError):
        FrameDescriber(DescribeParams(), **kwargs)
    with pytest.raises(FrameInputError, match="DescribeParams"):
        FrameDescriber({"cloud": {}})


def test_dead_worker_is_reported_and_replaced():
    rgb, depth, labels = FRAMES[0][1:]
    with FrameDescriber(DescribeParams(), None, workers=2, policy="pool") as d:
        ref = d(rgb, depth, labels, K)
        for pid in list(d._pool._processes):
            os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)
        with pytest.raises(DescriberError, match="died"):
            d(rgb, depth, labels, K)
        _same(d(rgb, depth, labels, K), ref)  # a fresh pool


def test_auto_policy_measures_both_ways_and_keeps_results(palette):
    """policy="auto": the first two frames try the pool and the calling process, a frame with one object
    stays local, later frames go the way measured faster (with a probe of the other way every 16th frame); every
    result equals describe_frame whichever way it went."""
    rgb, depth, labels = FRAMES[0][1:]
    ref = describe_frame(rgb, depth, labels, K, DescribeParams(), palette)
    with FrameDescriber(DescribeParams(), palette, workers=2) as d:
        assert d.policy == "auto"
        for i in range(2):
            _same(d(rgb, depth, labels, K), ref)
        assert d.mode_counts == {"pool": 1, "local": 1}  # exploration: one frame each way
        one = d(rgb, depth, labels, K, instance_ids=[2])
        assert d.mode_counts == {"pool": 1, "local": 2}  # one object: nothing to share
        _same(one, describe_frame(rgb, depth, labels, K, DescribeParams(), palette, instance_ids=[2]))
        for i in range(16):
            _same(d(rgb, depth, labels, K), ref)
        counts = d.mode_counts
        # which way the 16 later frames go depends on this machine's timings (with one probe of the other way); the
        # probe schedule itself is pinned down with injected timings in test_mode_policy_probes_the_other_way
        assert sum(counts.values()) == 19 and min(counts.values()) >= 2


def test_mode_policy_follows_the_measurements():
    from thor2exp.describer import _ModePolicy

    p = _ModePolicy("auto", probe_every=1000)
    for _ in range(3):  # pool: 10 ms fixed + 1 us per pixel; local: 2 us per pixel
        for work in (5_000, 40_000):
            p.record("pool", work, 0.010 + 1e-6 * work)
            p.record("local", work, 2e-6 * work)
    assert p.choose(3_000, 4) == "local"     # small frame: the pool's overhead dominates
    assert p.choose(60_000, 4) == "pool"     # large frame: sharing wins
    assert p.choose(60_000, 1) == "local"    # one object
    assert _ModePolicy("pool").choose(10, 5) == "pool" and _ModePolicy("local").choose(10 ** 6, 5) == "local"


def test_mode_policy_probes_the_other_way():
    from thor2exp.describer import _ModePolicy

    p = _ModePolicy("auto", probe_every=4)
    chosen = []
    for _ in range(12):
        mode = p.choose(10_000, 3)
        chosen.append(mode)
        p.record(mode, 10_000 + len(chosen), 0.050 if mode == "pool" else 0.010)  # local is always faster
    # one frame each way first, then local, except every 4th frame (frames 4, 8, 12) which probes the pool
    assert chosen[:2] == ["pool", "local"]
    assert [i + 1 for i, m in enumerate(chosen) if m == "pool" and i >= 2] == [4, 8, 12]
    p2 = _ModePolicy("auto", probe_every=1000, explore=2)  # a longer exploration on request
    seen = []
    for _ in range(4):
        seen.append(p2.choose(10_000, 3))
        p2.record(seen[-1], 10_000, 0.010)
    assert seen == ["pool", "local", "pool", "local"]


def test_mode_policy_compares_wall_per_cpu_second():
    """With the objects' CPU time recorded, auto compares wall time per CPU second, not raw wall times: a costly
    first frame (the flow rule) on the pool no longer makes the pool look slower than a cheap frame described here."""
    from thor2exp.describer import _ModePolicy

    raw, per_cpu = _ModePolicy("auto", probe_every=1000), _ModePolicy("auto", probe_every=1000)
    for p, with_cpu in ((raw, False), (per_cpu, True)):
        assert p.choose(10_000, 4) == "pool"
        p.record("pool", 10_000, 0.500, 0.900 if with_cpu else None)   # a heavy frame, on 2 workers: 0.56 s per CPU s
        assert p.choose(10_000, 4) == "local"
        p.record("local", 10_000, 0.050, 0.048 if with_cpu else None)  # a light frame, here: 1.04 s per CPU s
    assert raw.choose(10_000, 4) == "local"      # 0.5 s vs 0.05 s: the frames' costs, not the modes, differ
    assert per_cpu.choose(10_000, 4) == "pool"   # per CPU second the pool is ~2x faster
    for _ in range(4):  # later: the pool's overhead dominates small frames (ratio falls with the work)
        for work, ratio in ((2_000, 3.0), (50_000, 0.6)):
            per_cpu.record("pool", work, ratio * 0.01, 0.01)
            per_cpu.record("local", work, 1.0 * 0.01, 0.01)
    assert per_cpu.choose(2_000, 4) == "local" and per_cpu.choose(50_000, 4) == "pool"


def _uwis_tree(root):
    """Demo frames (six boxes / cylinders, 1280 x 720) written in the UW-IS layout; instance 6 is an ignored class."""
    import yaml

    from fabricate import write_rgb_png, write_u8_png, write_u16_png

    names = ["mug", "bowl", "plate", "padlock", "spoon", "ice_cream"]
    for vid, seeds in ((41, (0, 1)), (167, (2,))):
        images = root / str(vid) / "images"
        for j, seed in enumerate(seeds):
            rgb, depth, labels, _ = demo_frame(seed, K, noise_m=0.0005)
            fid = f"{j:06d}"
            write_rgb_png(images / f"{fid}_rgb.png", rgb)
            write_u16_png(images / f"{fid}_depth.png", np.round(np.nan_to_num(depth) * 1000))
            write_u8_png(images / f"{fid}_labels.png", labels)
            (images / f"{fid}_poses.yaml").write_text(yaml.safe_dump(
                {n: {"label": k} for k, n in enumerate(names, start=1) if (labels == k).any()}))


@pytest.mark.parametrize("workers", [1, 2])
def test_describe_reader_pass_equals_frame_by_frame(tmp_path, workers):
    """The pipelined dataset pass yields every decodable frame in order with describe_frame's result on its
    evaluated instances, counts a corrupt frame like reader.frames(), and stops its reading thread when the
    consumer leaves early."""
    import threading

    from fabricate import corrupt
    from thor2exp.data import UWISReader
    from thor2exp.errors import SkipCounter

    _uwis_tree(tmp_path)
    corrupt(tmp_path / "41" / "images" / "000001_depth.png")  # 5 evaluated objects: 5 corrupt_input
    reader = UWISReader(tmp_path)
    ref_counter = SkipCounter()
    ref = [(f, describe_frame(f.rgb, f.depth_m, f.labels, f.intrinsics, DescribeParams(), None, sorted(f.instances)))
           for f in UWISReader(tmp_path).frames(ref_counter)]
    with FrameDescriber(DescribeParams(), None, workers=workers, policy="pool" if workers > 1 else "auto") as d:
        got = list(d.describe_reader(reader, read_ahead=1))
        assert [g.frame.frame_id for g in got] == [f.frame_id for f, _ in ref] == ["41/000000", "167/000000"]
        assert all(len(g.result.objects) >= 4 for g in got)
        for g, (f, r) in zip(got, ref):
            assert np.array_equal(g.frame.labels, f.labels)
            _same(g.result, r)
            assert 6 not in [o.instance_id for o in g.result.objects]  # ice_cream (ignored) is not described
        assert reader.skips.by_reason == ref_counter.by_reason == {"corrupt_input": 5}
        before = threading.active_count()
        it = d.describe_reader(reader, frame_ids=reader.frame_ids()[::-1])
        first = next(it)
        assert first.frame.frame_id == "167/000000"
        it.close()  # leaving early joins the reading thread
        assert threading.active_count() <= before
        with pytest.raises(FrameInputError, match="read_ahead"):
            next(d.describe_reader(reader, read_ahead=0))
        if workers > 1:  # frames read in the workers: their RAM files are gone, also after leaving early
            shm = tmp_path / "shm"
            shm.mkdir()
            d.shm_dir = str(shm)
            again = list(d.describe_reader(reader, read_ahead=3))
            it = d.describe_reader(reader)
            next(it)
            it.close()
            assert not list(shm.iterdir())
            d.shm_dir = None  # no RAM file system: the frames travel pickled
            pickled = list(d.describe_reader(reader))
            reader.lock = threading.Lock()  # a reader that cannot be pickled: its pass reads on a thread here
            n_pool = d.mode_counts["pool"]
            for a, b in zip(list(d.describe_reader(reader)), got):
                assert np.array_equal(a.frame.rgb, b.frame.rgb)
                _same(a.result, b.result)
            assert d.mode_counts["pool"] == n_pool + len(got)  # described frame by frame (on the pool)
            del reader.lock
            for a, b in zip(again + pickled, got + got):
                assert a.frame.frame_id == b.frame.frame_id and a.frame.instances == b.frame.instances
                for name in ("rgb", "depth_m", "labels"):
                    x, y = getattr(a.frame, name), getattr(b.frame, name)
                    assert x.dtype == y.dtype and np.array_equal(x, y) and x.flags.writeable
                _same(a.result, b.result)
            assert d.mode_counts["pool"] == 3 * len(got) + 1 + len(got) + 1
            assert reader.skips.by_reason["corrupt_input"] == 4 * 5  # counted on the 4 full passes only
    with FrameDescriber(DescribeParams(), None) as d, pytest.raises(DatasetError, match="000001_depth.png"):
        list(d.describe_reader(UWISReader(tmp_path, strict=True)))


@pytest.mark.parametrize("workers", [1, 2])
def test_describe_reader_without_pixels(tmp_path, workers):
    """pixels=False: the same results and frame metadata, the image arrays None, and no RAM file written by the
    workers (the shm folder stays empty while frames are in flight); a non-bool is refused."""
    import time

    from thor2exp.data import UWISReader

    _uwis_tree(tmp_path / "data")
    reader = UWISReader(tmp_path / "data")
    shm = tmp_path / "shm"
    shm.mkdir()
    with FrameDescriber(DescribeParams(), None, workers=workers, policy="pool" if workers > 1 else "auto") as d:
        d.shm_dir = str(shm)
        full = list(d.describe_reader(reader))
        light = []
        for item in d.describe_reader(reader, read_ahead=3, pixels=False):
            time.sleep(0.05)  # let the workers finish the frames in flight
            assert not list(shm.iterdir())
            light.append(item)
        assert [a.frame.frame_id for a in light] == [b.frame.frame_id for b in full] and len(full) == 3
        for a, b in zip(light, full):
            assert a.frame.rgb is a.frame.depth_m is a.frame.labels is a.frame.points is None
            assert b.frame.rgb is not None
            for name in ("instances", "tags", "intrinsics", "ignored", "source_names", "skipped"):
                assert getattr(a.frame, name) == getattr(b.frame, name), name
            _same(a.result, b.result)
        with pytest.raises(FrameInputError, match="pixels"):
            next(d.describe_reader(reader, pixels=1))
