"""Describe frame after frame with a persistent pool of worker processes (robots, benchmarks, long runs).

:func:`~thor2exp.describe.describe_frame` is one call per frame in the calling process. Its per-object work is
many short NumPy / Qhull / OpenCV calls, so threads barely overlap (the GIL), and a fresh process pool per frame
would cost more than the frame. :class:`FrameDescriber` keeps ``workers`` processes alive, each holding the
parameters and the colour network, and sends them one object at a time::

    from thor2exp.describer import FrameDescriber

    with FrameDescriber(DescribeParams(), palette=net, workers=2) as describer:
        for rgb, depth_m, labels in frames:
            res = describer(rgb, depth_m, labels, intrinsics)     # a FrameResult, as describe_frame returns

What travels per object is the instance's window of the frame (its bounding box plus one pixel, the pixels the
cloud construction reads), not the whole frame: about 15 bytes per window pixel. Objects go largest first to
whichever worker is free; results come back in id order. The results are bit-for-bit those of
``describe_frame(...)`` with the same arguments (tested): every object is computed by the same code, on the
same pixel values, at the same frame coordinates (:func:`~thor2exp.geometry.object_window`).

``workers=1`` runs everything in the calling process (no pool). Worker processes start with ``spawn`` by
default (safe next to threaded libraries such as Open3D and torch); they are started and warmed up in the
constructor (about 1-2 s), so the first frame is as fast as the later ones. A worker that dies (killed, out
of memory) makes that call raise :class:`DescriberError`; the next call starts a fresh pool.
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Sequence

import numpy as np

from .camera import Intrinsics
from .describe import (DescribeParams, FrameResult, ObjectDescriptor, describe_frame, describe_planned,
                       describe_window, frame_plan, frame_result, largest_first, missing_instance)
from .errors import ObjectSkip, Thor2Error, is_disk_full
from .geometry import FrameWindow, object_window
from .geometry.checks import FrameInputError

if TYPE_CHECKING:
    from .data.frames import Frame, FrameReader
    from .errors import SkipCounter

__all__ = ["FrameDescriber", "DescriberError", "DescribedFrame"]

START_METHODS = ("spawn", "forkserver", "fork")


class DescriberError(Thor2Error, RuntimeError):
    """The worker pool of a :class:`FrameDescriber` failed (a worker died, or the describer is closed)."""


# -- worker side ---------------------------------------------------------------------------------------------------
# The state of one worker process, set once by the pool initializer (each process has its own copy).
_WORKER: dict[str, Any] = {}


def _init_worker(params: DescribeParams, palette: Any, barrier: Any) -> None:
    # One core per worker: the parallelism is across objects, so nested BLAS / OpenCV / Open3D threads would only
    # oversubscribe the machine. (The environment variables reach libraries loaded after this point.)
    for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[k] = "1"
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # pragma: no cover (threadpoolctl ships with scikit-learn, a dependency)
        pass
    import cv2

    cv2.setNumThreads(1)
    if params.facts.knn_backend == "open3d":
        # Open3D's KNN runs on every core unless told otherwise (it does not read OMP_NUM_THREADS): two workers
        # would each spread their KNN over both cores and slow each other down.
        import open3d as o3d

        o3d.utility.set_max_threads(1)
    _WORKER["params"] = params
    _WORKER["palette"] = palette
    _WORKER["barrier"] = barrier
    # Build the radius filter's cached stencils now rather than during the first frame (~10 ms): a flat 3 mm
    # grid patch puts points on both sides of the neighbour-count threshold.
    from .geometry import radius_outlier_mask

    g = np.arange(0.0, 0.2, 0.003)
    xs, ys = np.meshgrid(g, g)
    patch = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 1.0)], axis=1)
    radius_outlier_mask(patch, params.cloud.outlier_nb_points, params.cloud.outlier_radius_m)


def _ping() -> int:
    # Every worker's ping waits for all the others: the pings of the warm-up land on distinct, initialised workers.
    _WORKER["barrier"].wait(timeout=120)
    return os.getpid()


def _describe_task(window: FrameWindow, instance_id: int, intrinsics: Intrinsics
                   ) -> tuple[ObjectDescriptor | ObjectSkip, float]:
    # The outcome and this worker's CPU seconds for it (the auto policy's measure of the object's own work).
    c0 = time.thread_time()
    out = describe_window(window, instance_id, intrinsics, _WORKER["params"], _WORKER["palette"])
    return out, time.thread_time() - c0


def _picklable(reader: "FrameReader") -> bool:
    """Whether the reader can travel to the workers of a dataset pass (the executor pickles task arguments); one
    that cannot is read on a thread of the calling process instead."""
    import pickle

    try:
        pickle.dumps(reader, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:
        return False
    return True


def _install_reader(token: int, reader: "FrameReader", shm_dir: str | None = None) -> int:
    # One call per worker (the barrier makes each land on a distinct worker): the reader of a dataset pass, kept
    # until the next pass replaces it. The worker is one core of the pool: it decodes in its own thread.
    if getattr(reader, "decode_threads", 1) != 1:
        reader.decode_threads = 1  # type: ignore[attr-defined]  # same frame, no helper thread
    _WORKER["reader"] = (token, reader)
    _WORKER["shm_dir"] = shm_dir
    _WORKER["barrier"].wait(timeout=120)
    return os.getpid()


def _pass_task(token: int, frame_id: str, pixels: bool = True) -> tuple[str, Any, Any]:
    """Read frame ``frame_id`` with the installed reader and describe its evaluated instances, in this worker.

    Returns ``("corrupt", FrameDecodeError, None)`` or ``("ok", shipped frame, FrameResult)`` (``pixels=False``:
    the frame without its image arrays, pickled: nothing to write to the RAM file)."""
    from .data.frames import FrameDecodeError

    have, reader = _WORKER.get("reader", (None, None))
    if have != token:
        raise DescriberError("dataset pass: this worker has no reader for the pass (internal error)")
    try:
        frame = reader.load(frame_id)
    except FrameDecodeError as e:
        return "corrupt", e, None
    res = describe_frame(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics, _WORKER["params"],
                         _WORKER["palette"], sorted(frame.instances))
    if not pixels:
        return "ok", _without_pixels(frame), res
    return "ok", _ship_frame(frame, _WORKER.get("shm_dir")), res


def _without_pixels(frame: "Frame") -> "Frame":
    """``frame`` with its image arrays (rgb, depth_m, labels, points) set to None; the rest kept."""
    import dataclasses

    return dataclasses.replace(frame, rgb=None, depth_m=None, labels=None, points=None)


# -- frames from the workers to the calling process, through shared memory ------------------------------------------
_FRAME_ARRAYS = ("rgb", "depth_m", "labels", "points")
SHM_DIR = "/dev/shm"  # a RAM file system on Linux; where it is absent, frames travel pickled


@dataclass(frozen=True)
class _ShippedFrame:
    """A :class:`Frame` whose arrays were written to one file on a RAM file system: the frame without them, the
    file, and (field, dtype, shape, offset) per array. Pickling a 1280 x 720 frame (~10 MB) costs the receiving
    process ~12 ms of CPU; mapping the file costs ~0.1 ms (the pages are shared, not copied)."""

    frame: Any
    path: str
    arrays: tuple[tuple[str, str, tuple[int, ...], int], ...]


def _ship_frame(frame: "Frame", shm_dir: str | None) -> "Frame | _ShippedFrame":
    import dataclasses
    import tempfile

    if shm_dir is None or not os.path.isdir(shm_dir) or not os.access(shm_dir, os.W_OK):
        return frame
    specs: list[tuple[str, str, tuple[int, ...], int]] = []
    fd, path = tempfile.mkstemp(prefix="thor2exp-frame-", dir=shm_dir)
    try:
        with os.fdopen(fd, "wb") as f:
            offset = 0
            for name in _FRAME_ARRAYS:
                a = getattr(frame, name)
                if a is None:
                    continue
                a = np.ascontiguousarray(a)
                f.write(a.reshape(-1).view(np.uint8).data)
                specs.append((name, a.dtype.str, tuple(a.shape), offset))
                offset += a.nbytes
                pad = -offset % 64  # every array starts aligned
                if pad:
                    f.write(b"\0" * pad)
                    offset += pad
    except OSError as e:
        os.unlink(path)
        if is_disk_full(e):  # the RAM folder is full: send the frame itself (pickled; slower, same result)
            return frame
        raise
    except BaseException:
        os.unlink(path)
        raise
    light = dataclasses.replace(frame, **{name: None for name, *_ in specs})
    return _ShippedFrame(light, path, tuple(specs))


def _receive_frame(item: "Frame | _ShippedFrame") -> "Frame":
    """The frame of :func:`_ship_frame`, its arrays mapped copy-on-write from the file (removed at once; the
    mapping lives as long as the arrays)."""
    import dataclasses
    import mmap

    if not isinstance(item, _ShippedFrame):
        return item
    try:
        with open(item.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            buf = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_COPY) if size else b""
    finally:
        os.unlink(item.path)
    arrays = {name: np.frombuffer(buf, dtype=np.dtype(dt), count=int(np.prod(shape)), offset=off).reshape(shape)
              for name, dt, shape, off in item.arrays}
    return dataclasses.replace(item.frame, **arrays)


def _discard(item: "Frame | _ShippedFrame") -> None:
    if isinstance(item, _ShippedFrame):
        try:
            os.unlink(item.path)
        except FileNotFoundError:
            pass


# -- main side -----------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class DescribedFrame:
    """One frame of a dataset pass (:meth:`FrameDescriber.describe_reader`): the frame as read and its result.

    ``result`` describes the frame's evaluated instances (``frame.instances``), in id order."""

    frame: "Frame"
    result: FrameResult


_DONE = object()


class _ReadAhead:
    """Frames of ``reader`` loaded on a daemon thread, at most ``depth`` ahead of the consumer, in ``frame_ids``
    order. Corrupt frames are counted by the reader (``load_or_skip``) and not delivered; any other error is
    re-raised in the consumer at the place of its frame. :meth:`close` stops the thread early."""

    def __init__(self, reader: "FrameReader", frame_ids: Sequence[str], counter: "SkipCounter | None", depth: int):
        import queue

        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()

        def run() -> None:
            try:
                for fid in frame_ids:
                    if self._stop.is_set():
                        return
                    frame = reader.load_or_skip(fid, counter)
                    if frame is not None and not self._put(frame):
                        return
            except BaseException as e:  # delivered to the consumer in order
                self._put(e)
                return
            self._put(_DONE)

        self._thread = threading.Thread(target=run, daemon=True, name="thor2exp-read-ahead")
        self._thread.start()

    def _put(self, item: Any) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def __iter__(self) -> Iterator["Frame"]:
        while True:
            item = self._queue.get()
            if item is _DONE:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


POLICIES = ("auto", "pool", "local")


class _Fit:
    """Exponentially weighted least squares of a frame's wall time on its work (pixels of the objects' boxes)."""

    def __init__(self, decay: float = 0.85):
        self.decay = decay
        self.count = 0
        self.w = self.x = self.y = self.xx = self.xy = 0.0

    def add(self, x: float, y: float) -> None:
        d = self.decay
        self.count += 1
        self.w, self.x, self.y = d * self.w + 1.0, d * self.x + x, d * self.y + y
        self.xx, self.xy = d * self.xx + x * x, d * self.xy + x * y

    def predict(self, x: float, proportional: bool = True) -> float:
        mx, my = self.x / self.w, self.y / self.w
        var = self.xx / self.w - mx * mx
        if self.count >= 4 and var > 0.01 * mx * mx:
            b = (self.xy / self.w - mx * my) / var
            b = max(b, 0.0) if proportional else b  # a time grows with the work; a ratio may fall with it
            return max(my + b * (x - mx), 0.0)
        if not proportional:
            return my
        return my * x / mx if mx > 0 else my  # few or alike frames: time proportional to the work


class _ModePolicy:
    """Which way to describe a frame: on the worker pool or in the calling process.

    ``"pool"`` / ``"local"`` always; ``"auto"`` measures. Frames with fewer than two objects to describe stay in the
    calling process (nothing to share). Otherwise each mode's wall time per frame is fitted against the frame's work
    (the pixels of its objects' bounding boxes, known before any object is described). When :meth:`record` is
    given the CPU time the frame's objects took (the calling thread's when described here, the sum of the workers'
    when on the pool), the fitted value is the wall time per CPU second instead: how much of the objects' own work
    each mode turns into waiting. That ratio does not depend on how costly the frame's objects happened to be (a
    frame where the flow rule runs costs several times a plain one of the same size), so one frame of each mode
    already compares them fairly, where raw wall times of two different frames did not. The first frames alternate
    between the modes until each has ``explore`` (default one: exploring costs the slower mode's time on every
    frame it lasts), then every frame takes the mode predicted faster for its work (proportional to the work until
    a mode has four frames, then the fitted line), and every ``probe_every``-th frame the other one, so the choice
    follows a machine whose load changes. Both modes give the same results bit for bit, so the choice changes the
    speed only.
    """

    def __init__(self, policy: str, probe_every: int = 16, explore: int = 1):
        self.policy = policy
        self.probe_every = probe_every
        self.explore = explore
        self.fits = {"pool": _Fit(), "local": _Fit()}
        self.frames = 0
        self.used = {"pool": 0, "local": 0}
        self.ratios = False

    def choose(self, work: int, n_objects: int) -> str:
        if self.policy != "auto":
            return self.policy
        if n_objects < 2:
            return "local"
        self.frames += 1
        pool, local = self.fits["pool"], self.fits["local"]
        if pool.count < self.explore or local.count < self.explore:
            return "pool" if pool.count <= local.count else "local"
        prop = not self.ratios
        best = "pool" if pool.predict(work, prop) < local.predict(work, prop) else "local"
        if self.frames % self.probe_every == 0:
            return "local" if best == "pool" else "pool"
        return best

    def record(self, mode: str, work: int, seconds: float, cpu: float | None = None) -> None:
        self.used[mode] += 1
        if self.policy != "auto":
            return
        if cpu is not None:
            self.ratios = True  # every frame of a describer reports its CPU, so the fits stay in one unit
        self.fits[mode].add(float(work), seconds / max(cpu, 1e-6) if self.ratios and cpu is not None else seconds)


def _shutdown(pool: ProcessPoolExecutor) -> None:
    pool.shutdown(wait=True, cancel_futures=True)


def _refreeze(d: ObjectDescriptor | ObjectSkip) -> ObjectDescriptor | ObjectSkip:
    # Arrays arrive writeable from the worker; the in-process results are read-only, so these are too.
    if isinstance(d, ObjectDescriptor):
        for a in (d.images, d.embeddings):
            if a is not None:
                a.setflags(write=False)
    return d


class FrameDescriber:
    """Frame -> :class:`~thor2exp.describe.FrameResult`, with the objects on a persistent process pool.

    Parameters
    ----------
    params:
        :class:`~thor2exp.describe.DescribeParams` for every frame.
    palette:
        Colour network for TOPS2 (``None``: TOPS only). Each worker receives a copy once, at start.
    workers:
        Worker processes (>= 1). 1 = no pool: each call is :func:`~thor2exp.describe.describe_frame`. More
        workers than cores only adds overhead; the objects of one frame are the unit of parallelism.
    start_method:
        ``"spawn"`` (default), ``"forkserver"`` or ``"fork"`` (faster start; unsafe after threads were started).
    policy:
        With ``workers > 1``: ``"auto"`` (default) describes each frame on the pool or in the calling process,
        whichever its measurements predict faster for the frame's size (see below); ``"pool"`` always uses the
        pool, ``"local"`` never (the pool idles). Results are the same whichever way a frame goes.

    The pool wins when a frame has enough work to share and a core is free for each worker; it loses on small
    frames (sending the windows and collecting the results costs more than half the frame) and on a machine
    whose cores are busy with other work, where two workers only queue behind it. ``"auto"`` tries each mode on
    one frame, then fits each mode's wall time per CPU second of the objects' own work against the frame's work
    (the pixels of its objects' bounding boxes), probes the other mode every 16th frame, and keeps frames with one
    object in the calling process. :attr:`mode_counts` tells how many frames
    went each way.

    Use it as a context manager or call :meth:`close`; a describer that is garbage-collected shuts its pool
    down too. Scripts that use ``workers > 1`` with ``spawn`` need the ``if __name__ == "__main__":`` guard.
    """

    def __init__(self, params: DescribeParams = DescribeParams(), palette: Any = None, *, workers: int = 1,
                 start_method: str = "spawn", policy: str = "auto"):
        if not isinstance(params, DescribeParams):
            raise FrameInputError(f"params must be a DescribeParams, got {type(params).__name__}")
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise FrameInputError(f"workers={workers!r} must be an integer >= 1")
        if start_method not in START_METHODS:
            raise FrameInputError(f"start_method={start_method!r} must be one of {list(START_METHODS)}")
        if policy not in POLICIES:
            raise FrameInputError(f"policy={policy!r} must be one of {list(POLICIES)}")
        self.params = params
        self.palette = palette
        self.workers = workers
        self.start_method = start_method
        self.policy = policy
        self._policy = _ModePolicy(policy if workers > 1 else "local")
        self._pool: ProcessPoolExecutor | None = None
        self._finalizer: weakref.finalize | None = None
        self._closed = False
        self._pass_token = 0
        #: Where the workers of a dataset pass put each frame's arrays for this process (a RAM file system, one
        #: file per frame in flight, removed as soon as it is mapped); None or absent: the frames travel pickled.
        self.shm_dir: str | None = SHM_DIR
        if workers > 1:
            self._start()

    # -- pool lifecycle ----------------------------------------------------------------------------------------
    def _start(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context(self.start_method)
        pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_init_worker,
                                   initargs=(self.params, self.palette, ctx.Barrier(self.workers)))
        self._pool = pool
        self._finalizer = weakref.finalize(self, _shutdown, pool)
        # Start every worker now (the executor would start them one submission at a time) and wait until each
        # has run its initializer, so the first frame does not pay for process start-up and imports.
        try:
            pids = {f.result() for f in [pool.submit(_ping) for _ in range(self.workers)]}
            assert len(pids) == self.workers
        except (BrokenProcessPool, threading.BrokenBarrierError) as e:
            self._drop_pool()
            raise DescriberError(f"the worker processes could not start ({e}); with start_method='spawn' a "
                                 "script needs an `if __name__ == '__main__':` guard") from None

    def _drop_pool(self) -> None:
        if self._finalizer is not None:
            self._finalizer()  # shuts the pool down (once)
        self._pool, self._finalizer = None, None

    def close(self) -> None:
        """Stop the worker processes. Calling the describer afterwards raises :class:`DescriberError`."""
        self._drop_pool()
        self._closed = True

    def __enter__(self) -> "FrameDescriber":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- describing -----------------------------------------------------------------------------------------------
    def __call__(self, rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
                 instance_ids: Iterable[int] | None = None) -> FrameResult:
        return self.describe(rgb, depth_m, labels, intrinsics, instance_ids)

    def describe(self, rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
                 instance_ids: Iterable[int] | None = None) -> FrameResult:
        """Describe every instance of one frame; same arguments and result as
        :func:`~thor2exp.describe.describe_frame` (without ``params`` / ``palette``, given at construction)."""
        if self._closed:
            raise DescriberError("this FrameDescriber is closed; create a new one")
        if self.workers == 1:
            return describe_frame(rgb, depth_m, labels, intrinsics, self.params, self.palette, instance_ids)
        t0 = time.perf_counter()
        rgb, depth_m, labels, boxes, ids = frame_plan(rgb, depth_m, labels, intrinsics, instance_ids)
        work = sum((b[1] - b[0]) * (b[3] - b[2]) for k, b in boxes.items() if k in set(ids))
        mode = self._policy.choose(work, sum(k in boxes for k in ids))
        if mode == "local":
            c0 = time.thread_time()
            res = describe_planned(rgb, depth_m, labels, intrinsics, boxes, ids, self.params, self.palette)
            cpu = time.thread_time() - c0
        else:
            res, cpu = self._describe_on_pool(rgb, depth_m, labels, intrinsics, boxes, ids)
        self._policy.record(mode, work, time.perf_counter() - t0, cpu)
        return res

    def describe_reader(self, reader: "FrameReader", frame_ids: Sequence[str] | None = None,
                        counter: "SkipCounter | None" = None, read_ahead: int = 2, *, pixels: bool = True
                        ) -> Iterator[DescribedFrame]:
        """A dataset pass: every frame of ``reader`` read and described, the reading of the next frames overlapped
        with the describing of the current one.

        With ``workers > 1`` (policy ``"auto"`` or ``"pool"``) whole frames go to the workers: each worker reads a
        frame with its copy of the reader (sent once per pass) and describes it, so reading, which costs about as
        much as describing, is shared between the cores too; up to ``workers + read_ahead`` frames are in flight,
        and each frame's arrays come back through a file in :attr:`shm_dir` (a RAM file system, mapped, not
        copied). A reader that cannot be pickled, ``policy="local"`` and ``workers=1`` read on a thread of the
        calling process instead (up to ``read_ahead`` frames ahead; decoding PNGs mostly releases the GIL) while
        the calling process describes.

        Yields a :class:`DescribedFrame` per decodable frame, in ``frame_ids`` order (default: all of the reader's),
        describing the frame's evaluated instances (``frame.instances``; ignored classes are not described). Like
        :meth:`~thor2exp.data.frames.FrameReader.frames`, corrupt frames and the frames' per-object skips are counted
        in ``counter`` (default: ``reader.skips``) and a strict reader raises; the skips of the describing step are
        in each ``result.skipped``. Results are those of ``describe_frame`` on each frame. Leaving the loop early
        stops the reading thread.

        ``pixels=False``: each ``item.frame`` keeps its metadata (``frame_id``, ``tags``, ``intrinsics``,
        ``instances``, ``ignored``, ``source_names``, ``skipped``) but not its image arrays (``rgb``, ``depth_m``,
        ``labels``, ``points`` are None), for a pass that keeps only the results: the workers then do not write
        the ~10 MB of a 1280 x 720 frame to the RAM file (~5 ms of a worker's CPU per frame).
        """
        if isinstance(read_ahead, bool) or not isinstance(read_ahead, int) or read_ahead < 1:
            raise FrameInputError(f"read_ahead={read_ahead!r} must be an integer >= 1")
        if not isinstance(pixels, bool):
            raise FrameInputError(f"pixels={pixels!r} must be True or False")
        if self._closed:
            raise DescriberError("this FrameDescriber is closed; create a new one")
        ids = reader.frame_ids() if frame_ids is None else list(frame_ids)
        if self.workers > 1 and self.policy != "local":
            if _picklable(reader):
                yield from self._pass_on_pool(reader, ids, counter, read_ahead, pixels)
                return
        ahead = _ReadAhead(reader, ids, counter, read_ahead)
        try:
            for frame in ahead:
                res = self.describe(frame.rgb, frame.depth_m, frame.labels, frame.intrinsics, sorted(frame.instances))
                yield DescribedFrame(frame if pixels else _without_pixels(frame), res)
        finally:
            ahead.close()

    def _pass_on_pool(self, reader: "FrameReader", ids: Sequence[str], counter: "SkipCounter | None",
                      read_ahead: int, pixels: bool = True) -> Iterator[DescribedFrame]:
        # Whole frames to the workers: each reads its frame (decoding is half of a frame's work) and describes it;
        # the frame comes back through shared memory. Up to workers + read_ahead frames are in flight.
        import collections

        from .data.frames import record_skips

        if self._pool is None:
            self._start()
        pool = self._pool
        assert pool is not None
        self._pass_token += 1
        token = self._pass_token
        counter = reader.skips if counter is None else counter
        pending: collections.deque = collections.deque()
        todo = iter(ids)

        def submit_next() -> None:
            fid = next(todo, None)
            if fid is not None:
                pending.append((fid, pool.submit(_pass_task, token, fid, pixels)))

        try:
            for f in [pool.submit(_install_reader, token, reader, self.shm_dir) for _ in range(self.workers)]:
                f.result()
            for _ in range(self.workers + read_ahead):
                submit_next()
            while pending:
                fid, fut = pending.popleft()
                kind, item, res = fut.result()
                submit_next()  # keep the workers busy while this frame is consumed
                if kind == "corrupt":
                    reader.count_corrupt(fid, item, counter)
                    continue
                frame = _receive_frame(item)
                record_skips(counter, frame)
                for o in res.objects:
                    _refreeze(o)
                self._policy.used["pool"] += 1
                yield DescribedFrame(frame, res)
        except (BrokenProcessPool, threading.BrokenBarrierError):
            self._drop_pool()
            raise DescriberError("a worker process of the FrameDescriber died (killed, or out of memory) during "
                                 "the dataset pass; the next call starts a fresh pool") from None
        finally:
            for _, fut in pending:  # left early or failed: drop the frames still in flight
                if not fut.cancel():
                    try:
                        kind, item, _ = fut.result()
                    except BaseException:
                        continue
                    if kind == "ok":
                        _discard(item)

    @property
    def mode_counts(self) -> dict[str, int]:
        """Frames described so far on the pool (``"pool"``) and in the calling process (``"local"``)."""
        return dict(self._policy.used)

    def _describe_on_pool(self, rgb: np.ndarray, depth_m: np.ndarray, labels: np.ndarray, intrinsics: Intrinsics,
                          boxes: dict[int, tuple[int, int, int, int]], ids: list[int]) -> tuple[FrameResult, float]:
        # The frame's result and the workers' CPU seconds for its objects.
        if self._pool is None:
            self._start()
        pool = self._pool
        assert pool is not None
        outcomes: list[ObjectDescriptor | ObjectSkip | None] = [None] * len(ids)
        futures: dict[int, Future] = {}
        compat = self.params.cloud.boundary_compat
        try:
            for i in largest_first(ids, boxes):
                k = ids[i]
                if k not in boxes:
                    outcomes[i] = missing_instance(k)
                    continue
                window = object_window(rgb, depth_m, labels, boxes[k], compat)
                futures[i] = pool.submit(_describe_task, window, k, intrinsics)
            cpu = 0.0
            for i, f in futures.items():
                out, seconds = f.result()
                outcomes[i] = _refreeze(out)
                cpu += seconds
        except BrokenProcessPool:
            self._drop_pool()
            raise DescriberError("a worker process of the FrameDescriber died (killed, or out of memory) while "
                                 "describing this frame; the next call starts a fresh pool") from None
        return frame_result(ids, outcomes), cpu
