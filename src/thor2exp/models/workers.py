"""The worker processes of ``thor2-train jobs=N``: threads, signals, parent death, progress.

* :func:`thread_plan`: each of N workers gets ``max(1, cores // N)`` torch / OpenMP / MKL / OpenBLAS threads
  (``cores`` = the CPUs this process may run on), unless the user set ``OMP_NUM_THREADS`` (then every worker uses
  that). :func:`child_environment` puts the thread variables into the environment the spawned workers start with,
  so they hold before the worker imports torch; :func:`init_worker` also calls ``torch.set_num_threads``.
* :func:`init_worker` (the pool initializer) makes the worker stop with its parent
  (:func:`thor2exp.interrupt.die_with_parent`), leaves SIGINT to the parent (a terminal's Ctrl-C reaches the whole
  process group; the parent stops the pool), and turns the first SIGTERM into :class:`~thor2exp.interrupt.Interrupted`,
  which unwinds the training (a checkpoint being written is removed, the last complete one stays); the worker
  then exits with status 143 (:func:`exit_interrupted`).
* Progress: the worker reports finished epochs through the queue it was given; the parent's
  :class:`ProgressPump` thread moves the models bar.

Like the ``FrameDescriber`` pool (docs/ARCHITECTURE.md), a worker keeps what its initializer gave it
(:data:`WORKER_STATE`: the progress queue) for its lifetime; nothing else is process-wide.
"""

from __future__ import annotations

import contextlib
import os
import queue as queue_mod
import signal
import threading
from typing import Any, Callable, Iterator, Mapping

from ..interrupt import Interrupted, die_with_parent

__all__ = ["THREAD_VARS", "available_cores", "thread_plan", "child_environment", "init_worker", "WORKER_STATE",
           "exit_interrupted", "worker_report", "say", "ProgressPump"]

#: Environment variables that size the thread pools of torch (OpenMP) and the BLAS libraries.
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")

#: What the pool initializer gave this worker process (empty in the parent).
WORKER_STATE: dict[str, Any] = {}


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask; ``os.cpu_count()`` where there is none)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def thread_plan(n_jobs: int, environ: Mapping[str, str] | None = None, cores: int | None = None) -> dict[str, Any]:
    """Threads per worker for ``n_jobs`` workers: ``{"threads", "source", "env"}`` (``env``: the variables to
    give the workers; empty when the user chose ``OMP_NUM_THREADS``)."""
    environ = os.environ if environ is None else environ
    user = str(environ.get("OMP_NUM_THREADS", "")).strip()
    if user:
        try:
            n = int(user)
        except ValueError:
            n = 0
        if n >= 1:
            return {"threads": n, "source": f"OMP_NUM_THREADS={user} (set by the user)", "env": {}}
    cores = available_cores() if cores is None else int(cores)
    n = max(1, cores // max(1, int(n_jobs)))
    return {"threads": n, "source": f"{cores} cores // {n_jobs} jobs", "env": {v: str(n) for v in THREAD_VARS}}


@contextlib.contextmanager
def child_environment(env: Mapping[str, str]) -> Iterator[None]:
    """Set ``env`` in ``os.environ`` inside the block (processes spawned there inherit it), restore it after.
    The parent's own thread pools are already sized; only children see the change."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update({k: str(v) for k, v in env.items()})
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def init_worker(parent_pid: int, threads: int, progress_queue: Any = None) -> None:
    """Pool initializer of a training worker (module doc)."""
    die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    seen: list[int] = []

    def on_term(signum, frame):  # noqa: ARG001
        if seen:  # a second SIGTERM (the parent-death watch, a second kill) while the first unwinds
            return
        seen.append(signum)
        raise Interrupted(signum)

    signal.signal(signal.SIGTERM, on_term)
    import torch

    torch.set_num_threads(max(1, int(threads)))
    WORKER_STATE.update(queue=progress_queue, threads=torch.get_num_threads(), parent=parent_pid)


def exit_interrupted(e: Interrupted) -> None:
    """End a worker stopped by a signal at once with 128 + the signal (its result is not wanted any more: the
    parent is stopping, or gone)."""
    os._exit(e.exit_code)


def worker_report(group: Any) -> Callable[[int, int], None]:
    """A ``report(done_epochs, max_epochs)`` for :func:`thor2exp.models.console.epoch_progress` in a worker."""
    q = WORKER_STATE.get("queue")

    def report(done: int, max_epochs: int) -> None:
        if q is not None:
            with contextlib.suppress(Exception):  # a parent that is gone must not stop the training here
                q.put((group, int(done), int(max_epochs)))

    return report


def write_line(line: str) -> None:
    """Print one line above the progress bars of this process (``tqdm.write``: the bar is redrawn below it)."""
    from tqdm.auto import tqdm

    tqdm.write(line)


def say(line: str) -> None:
    """Print one line for the user: in a worker, through the parent (:class:`ProgressPump`), so it does not cut
    through the parent's progress bar; elsewhere above this process's bars."""
    q = WORKER_STATE.get("queue")
    if q is None:
        write_line(line)
        return
    with contextlib.suppress(Exception):
        q.put(("say", str(line)))


class ProgressPump:
    """A daemon thread in the parent: reads ``(group, done, max)`` from ``progress_queue`` into ``report`` and
    ``("say", line)`` into :func:`write_line`."""

    def __init__(self, progress_queue: Any, report: Callable[[Any, int, int], None]):
        self.q, self.report = progress_queue, report
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="thor2exp-train-progress", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                item = self.q.get(timeout=0.2)
            except queue_mod.Empty:
                continue
            except (EOFError, OSError, ValueError):
                return
            with contextlib.suppress(Exception):
                if item[0] == "say":
                    write_line(item[1])
                else:
                    self.report(*item)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(1.0)
        while True:  # lines the workers sent last
            try:
                item = self.q.get_nowait()
            except (queue_mod.Empty, EOFError, OSError, ValueError):
                return
            if item[0] == "say":
                write_line(item[1])
