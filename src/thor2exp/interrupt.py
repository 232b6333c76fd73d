"""SIGINT / SIGTERM for the apps: stop the worker pools, keep what is finished, exit with 130 / 143.

The apps' pools (descriptor cache, renderer, FrameDescriber) start their workers with ``spawn`` and write every
result atomically (temporary file or folder + rename), so whatever a worker had not finished leaves no trace and
a rerun resumes. What this module adds is the stop itself:

* :func:`handle_signals` (used by :mod:`thor2exp.cli` around one app run) turns SIGTERM and SIGINT into an
  :class:`Interrupted` exception in the main process, after terminating every worker process it started
  (``multiprocessing.active_children``). The exception unwinds the pools' own ``finally`` blocks, which join the
  (now dead) workers. Without it a SIGTERM kills only the main process and the workers run on as orphans.
* :func:`die_with_parent` (called first thing in a worker) makes a worker stop when its parent dies, however
  it died (SIGKILL included): Linux' ``PR_SET_PDEATHSIG`` plus a thread that polls ``os.getppid()``.
* A Ctrl-C in a terminal signals the whole process group; the workers started inside :func:`handle_signals`
  inherit SIGINT blocked, so the main process, not each worker, decides what happens (no worker tracebacks).
  :func:`ignore_interrupts_in_worker` does the same for a pool started elsewhere (call it in its initializer).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import threading
from typing import Iterator

__all__ = ["Interrupted", "EXIT_CODES", "handle_signals", "startup_signals", "startup_signal_seen",
           "ignore_interrupts_in_worker", "stop_workers", "die_with_parent"]

#: Conventional exit status of a run stopped by a signal: 128 + the signal number.
EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class Interrupted(BaseException):
    """The run was stopped by SIGINT / SIGTERM. A ``BaseException`` (like ``KeyboardInterrupt``), so code that
    catches ``Exception`` to count or report failures does not swallow it."""

    def __init__(self, signum: int, kept: str | None = None):
        self.signum = int(signum)
        #: What the app kept and how it resumes, in its own words (the app runner prints it when set).
        self.kept = kept
        super().__init__(signal.Signals(self.signum).name)

    def __reduce__(self):  # so it survives a trip back from a worker process
        return (type(self), (self.signum, self.kept))

    @property
    def exit_code(self) -> int:
        return EXIT_CODES.get(self.signum, 128 + self.signum)


def stop_workers(timeout: float = 5.0) -> int:
    """Terminate (SIGTERM, then SIGKILL after ``timeout`` s) every live process this process started through
    ``multiprocessing``; returns how many there were."""
    children = multiprocessing.active_children()
    for p in children:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in children:
        with contextlib.suppress(Exception):
            p.join(timeout)
            if p.is_alive():
                p.kill()
                p.join(1.0)
    return len(children)


def ignore_interrupts_in_worker() -> None:
    """For pool workers: ignore SIGINT (the main process stops the pool); SIGTERM keeps its default (die)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: The signal that carries a Ctrl-C from the watcher thread to the main thread (see :func:`handle_signals`).
_FORWARD = signal.SIGUSR1


@contextlib.contextmanager
def startup_signals() -> Iterator[dict[str, int | None]]:
    """Around a whole console script: SIGINT / SIGTERM raise :class:`Interrupted` from the first line on, also
    while Hydra composes the config and the app imports torch / Lightning (seconds, before :func:`handle_signals`
    takes over with the workers). Without it a Ctrl-C then printed a traceback through those imports, and a
    SIGINT in a run started with SIGINT ignored (``nohup ... &``) was lost until the app installed its handler.

    Yields ``{"seen": signum | None}``: an exception raised inside an import can leave that module half
    initialised, so what reaches the caller may be another error the interrupted import caused (a RecursionError
    in numpy, an ImportError); the caller treats any exception after ``seen`` was set as the stop. A second
    signal exits at once (``os._exit``). No worker exists yet at start-up; :func:`handle_signals` replaces these
    handlers inside the app and restores them after. Everything is restored on leaving the block."""
    state: dict[str, int | None] = {"seen": None}

    def on_signal(signum, frame):  # noqa: ARG001
        if state["seen"] is not None:
            os._exit(EXIT_CODES.get(state["seen"], 128 + int(state["seen"])))
        state["seen"] = signum
        raise Interrupted(signum)

    on_signal.thor2exp_startup = state  # type: ignore[attr-defined]  (startup_signal_seen reads it)
    previous = {s: signal.signal(s, on_signal) for s in EXIT_CODES}
    try:
        yield state
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def startup_signal_seen() -> int | None:
    """The signal :func:`startup_signals` has taken, if its handler is the one installed now and it has taken one;
    else ``None`` (also inside :func:`handle_signals`, whose handler is installed then). Lets code between the two
    (an app function before its runner starts) tell an error caused by an interrupted import from a real one."""
    state = getattr(signal.getsignal(signal.SIGINT), "thor2exp_startup", None)
    return None if state is None else state["seen"]


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Within the block, SIGINT / SIGTERM stop the worker processes and raise :class:`Interrupted`.

    SIGINT is blocked in the main thread, so every worker process started inside the block inherits it blocked
    (the signal mask survives ``spawn``'s fork + exec, from the very first instruction of the worker, imports
    included): a Ctrl-C, which a terminal sends to the whole process group, reaches the main process only. A
    watcher thread takes it (``sigtimedwait``) and hands it to the main thread as SIGUSR1, which interrupts a
    blocking wait there at once. A second signal while the first one unwinds kills the remaining workers and
    exits at once (``os._exit``). Everything is restored on leaving the block.
    """
    state: dict[str, int | None] = {"seen": None}

    def on_signal(signum, frame):  # noqa: ARG001
        signum = signal.SIGINT if signum == _FORWARD else signum
        if state["seen"] is not None:
            for p in multiprocessing.active_children():
                with contextlib.suppress(Exception):
                    p.kill()
            os._exit(EXIT_CODES.get(state["seen"], 128 + signum))
        state["seen"] = signum
        stop_workers()
        raise Interrupted(signum)

    # A start-up signal (startup_signals) whose Interrupted some library code swallowed (a catch-all handler in
    # an import, a ``__del__``) has still stopped the run: nothing starts after it.
    early = startup_signal_seen()
    if early is not None:
        raise Interrupted(early)
    previous = {s: signal.signal(s, on_signal) for s in (*EXIT_CODES, _FORWARD)}
    # multiprocessing starts its resource tracker with SIGINT / SIGTERM blocked and *unblocks* them afterwards,
    # which would undo the block below: start it first (a no-op when it runs already).
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    stop = threading.Event()
    main = threading.main_thread().ident

    def watch() -> None:  # runs with SIGINT blocked too (inherited), so only sigtimedwait takes it
        # Every other signal blocked here as well, so that none is delivered to this thread: CPython's
        # sigtimedwait, interrupted by a handled signal (EINTR) when its timeout is up, returns a siginfo it never
        # filled in (garbage, not None), which was taken for a Ctrl-C ("stopped by SIGINT" with no SIGINT sent:
        # a submitit job, whose SIGUSR2 / SIGCONT handlers ran on this thread). Process-directed signals go to
        # the main thread, where Python runs their handlers anyway. And only a siginfo that says SIGINT counts.
        signal.pthread_sigmask(signal.SIG_BLOCK, signal.valid_signals())
        while not stop.is_set():
            info = signal.sigtimedwait({signal.SIGINT}, 0.2)
            if info is not None and info.si_signo == signal.SIGINT and not stop.is_set():
                signal.pthread_kill(main, _FORWARD)

    watcher = threading.Thread(target=watch, name="thor2exp-sigint", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        stop.set()
        watcher.join(1.0)
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        for s, h in previous.items():
            signal.signal(s, h)


#: ``prctl`` option: the signal the kernel sends this process when the thread that started it exits (Linux).
_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int, signum: int = signal.SIGTERM, poll_s: float = 0.5,
                    grace_s: float = 10.0) -> None:
    """Make the calling (worker) process stop when the process ``parent_pid`` that started it goes away.

    On Linux the kernel sends ``signum`` at the parent's death (``prctl(PR_SET_PDEATHSIG)`` through ctypes);
    everywhere a daemon thread polls ``os.getppid()`` every ``poll_s`` s and, once the worker has been
    re-parented, sends ``signum`` to the worker itself, so the worker's own handler unwinds as for a normal stop
    (temporary files removed, the last checkpoint kept). A worker still alive ``grace_s`` s later is ended with
    ``os._exit(128 + signum)``. A parent that died before this call is noticed at once."""
    import ctypes
    import ctypes.util
    import sys
    import time

    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os.kill(os.getpid(), signum)
        time.sleep(grace_s)
        os._exit(128 + int(signum))

    threading.Thread(target=watch, name="thor2exp-parent-watch", daemon=True).start()
