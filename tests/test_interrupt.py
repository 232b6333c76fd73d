"""thor2exp.interrupt's signal handling, in-process: what the app runner's Ctrl-C watcher takes for a Ctrl-C."""

from __future__ import annotations

import signal
import threading
import time

from thor2exp.interrupt import handle_signals


def test_a_handled_signal_on_the_watcher_thread_is_not_taken_for_a_ctrl_c():
    """CPython's ``signal.sigtimedwait``, interrupted by a handled signal just when its timeout is up, returns a
    siginfo it never filled in instead of ``None``. The watcher took that for a SIGINT: a submitit job whose
    SIGUSR2 / SIGCONT handlers ran on the watcher thread stopped with "stopped by SIGINT" that nobody sent (1 in 3
    runs of the submitit launcher test). Here a handled signal is sent to the watcher thread every ~0.5 ms for
    3 s, ~15 of its 0.2 s waits: no Interrupted (on the old watcher it came within the first second)."""
    received = []
    old = signal.signal(signal.SIGUSR2, lambda signum, frame: received.append(signum))
    try:
        with handle_signals():
            watcher = next(t for t in threading.enumerate() if t.name == "thor2exp-sigint")
            end = time.monotonic() + 3.0
            sent = 0
            while time.monotonic() < end:
                signal.pthread_kill(watcher.ident, signal.SIGUSR2)
                sent += 1
                time.sleep(0.0005)
            # a process-directed one still reaches its handler (on the main thread)
            signal.raise_signal(signal.SIGUSR2)
            time.sleep(0.05)
    finally:
        signal.signal(signal.SIGUSR2, old)
    assert sent > 1000 and received, (sent, len(received))


def test_a_real_sigint_still_stops_the_block():
    """The same watcher still hands a real SIGINT to the main thread at once (sent to the watcher thread itself:
    a process-directed one may go to any thread that does not block it, and threads the test process started
    before the block, e.g. at import, do not)."""
    from thor2exp.interrupt import Interrupted

    t0 = time.monotonic()
    try:
        with handle_signals():
            watcher = next(t for t in threading.enumerate() if t.name == "thor2exp-sigint")
            timer = threading.Timer(0.3, lambda: signal.pthread_kill(watcher.ident, signal.SIGINT))
            timer.start()
            time.sleep(5.0)
        raise AssertionError("no Interrupted")
    except Interrupted as e:
        assert e.signum == signal.SIGINT and time.monotonic() - t0 < 2.0, time.monotonic() - t0


def test_a_start_up_signal_that_library_code_swallowed_still_stops_the_run(capsys):
    """A start-up SIGTERM whose Interrupted a bare ``except:`` (an import, a ``__del__``) swallowed: the app's
    runner does not start (handle_signals raises it at its entry), and a console script whose entry returned
    anyway exits 143 with the one line instead of 0."""
    import pytest

    from thor2exp import cli
    from thor2exp.interrupt import Interrupted, startup_signals

    def swallow() -> None:
        try:
            signal.raise_signal(signal.SIGTERM)
        except BaseException:  # noqa: BLE001  (what the library code did)
            pass

    with startup_signals():
        swallow()
        with pytest.raises(Interrupted) as e:
            with handle_signals():
                raise AssertionError("the runner's block began")
    assert e.value.signum == signal.SIGTERM

    with pytest.raises(SystemExit) as stop:
        cli._run_stoppable("thor2-demo", swallow)
    assert stop.value.code == 143
    assert capsys.readouterr().err.startswith("thor2-demo: stopped by SIGTERM while starting a job")
