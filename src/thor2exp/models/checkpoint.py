"""Training checkpoints of ``thor2-train``: written in place, atomically, and one writer per group at a time.

* :class:`AtomicCheckpointIO` (a Lightning ``CheckpointIO`` plugin) writes ``torch.save`` straight into a
  hidden temporary file beside the destination (``.<name>.tmp-<pid>``) and renames it into place. Lightning's
  own writer stages the file through fsspec's transaction (a temporary file in the system temp folder, then a
  move), which left a 30 MB ``last.ckpt.tmp`` behind on a full disk. Any failure removes the temporary file; an
  out-of-space failure (ENOSPC, EDQUOT, a short write) becomes a :class:`~thor2exp.errors.DiskFullError` naming
  the file and the config key to change.
* :func:`epoch_checkpoint` is the callback that writes ``last.ckpt`` after every n-th epoch and after the last
  one. It is a Lightning ``Checkpoint`` callback, so it runs after the LightningModule's ``on_train_epoch_end``:
  the epoch's metrics are logged and the module's state is final when it is saved.
* :func:`group_lock` holds an exclusive ``flock`` on ``<work>/.lock`` while a group trains, so a second run on the
  same library folder (or a leftover worker) cannot write the same checkpoint; :func:`remove_stale_temps` drops
  temporary files of writers that no longer exist.
* :func:`checkpoint_epoch` reads a checkpoint's epoch without loading its tensors (memory-mapped).

Resume semantics (Lightning 2.6): a checkpoint written at the end of the 0-based epoch ``e`` records
``epoch = e``; ``Trainer.fit(ckpt_path=...)`` continues with epoch ``e + 1``, so ``e + 1`` epochs are done.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

import torch
from lightning.fabric.plugins import TorchCheckpointIO
from lightning.pytorch.callbacks import Checkpoint

from ..cache.units import pid_alive
from ..errors import ConfigError, DiskFullError, is_disk_full

__all__ = ["AtomicCheckpointIO", "epoch_checkpoint", "write_atomically", "group_lock", "remove_stale_temps",
           "checkpoint_epoch", "TEMP_MARK"]

log = logging.getLogger(__name__)

#: Temporary files are ``.<destination name><TEMP_MARK><pid>`` in the destination's folder.
TEMP_MARK = ".tmp-"


def _temp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")


def write_atomically(path: str | Path, write: Callable[[BinaryIO], Any], key: str) -> Path:
    """``write(f)`` into a temporary file in ``path``'s folder, then rename it onto ``path``.

    Nothing is left behind on failure (any exception, a signal's ``Interrupted`` included). An out-of-space
    failure raises :class:`DiskFullError` (``disk full while writing <path>: free space or point <key>
    elsewhere``). The file gets the mode a plain ``open`` would give it (0666 minus the umask)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        if is_disk_full(e):
            raise DiskFullError(path.parent, key) from e
        raise
    tmp = _temp_path(path)
    try:
        with open(tmp, "wb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        stop = _stop_in_chain(e)
        if stop is not None and stop is not e:  # a signal's Interrupted inside torch.save comes out as RuntimeError
            raise stop
        if isinstance(e, Exception) and _disk_full_in_chain(e):
            raise DiskFullError(path, key) from e
        raise
    return path


def _disk_full_in_chain(exc: BaseException) -> bool:
    """:func:`~thor2exp.errors.is_disk_full` of ``exc`` or of an exception it arose from (``torch.save`` turns the
    file's ``OSError(ENOSPC)`` into a ``RuntimeError``)."""
    seen = 0
    while exc is not None and seen < 8:
        if is_disk_full(exc):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def _stop_in_chain(exc: BaseException) -> BaseException | None:
    """The first ``BaseException`` that is not an ``Exception`` (``Interrupted``, ``KeyboardInterrupt``) among
    ``exc`` and the exceptions it arose from."""
    seen = 0
    while exc is not None and seen < 8:
        if not isinstance(exc, Exception):
            return exc
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into ``.<name>.tmp-<pid>`` beside the destination, then ``os.replace`` (module doc);
    ``key`` is the config key a disk-full error names."""

    def __init__(self, key: str = "library_dir"):
        super().__init__()
        self.key = key

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO.save_checkpoint takes no storage_options")
        write_atomically(path, lambda f: torch.save(checkpoint, f), self.key)


def epoch_checkpoint(path: str | Path, every: int, extra: dict[str, Any] | None = None):
    """Lightning callback: ``path`` (``last.ckpt``) after every ``every``-th epoch and after the last epoch,
    with the optimizer and loop states (a rerun resumes from it) and the plain values ``extra`` as top-level
    entries. Pass ``enable_checkpointing=True`` to the Trainer (it is a ``Checkpoint`` callback; Lightning then
    adds no checkpoint callback of its own)."""
    path = Path(path)
    every = int(every)
    if every < 1:
        raise ConfigError(f"checkpoint_every_n_epochs={every}: an integer >= 1")

    class EpochCheckpoint(Checkpoint):
        def on_train_epoch_end(self, trainer, pl_module) -> None:
            done = trainer.current_epoch + 1
            if done % every and done != trainer.max_epochs:
                return
            trainer.save_checkpoint(str(path), weights_only=False)

        def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
            checkpoint.update(extra or {})

    return EpochCheckpoint()


def remove_stale_temps(folder: str | Path) -> list[Path]:
    """Delete the temporary files (``.<name>.tmp-<pid>``, and Lightning's ``<name>.tmp``) in ``folder`` whose
    writer is gone; returns what was removed. Call it holding :func:`group_lock`."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.iterdir():
        name = p.name
        stale = False
        if name.startswith(".") and TEMP_MARK in name:
            pid = name.rsplit(TEMP_MARK, 1)[1]
            stale = not pid.isdigit() or (int(pid) != os.getpid() and not pid_alive(int(pid)))
        elif name.endswith(".ckpt.tmp"):  # written by earlier versions through Lightning's writer
            stale = True
        if stale and p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
    return removed


@contextlib.contextmanager
def group_lock(work: str | Path, what: str) -> Iterator[Path]:
    """Hold an exclusive lock on ``<work>/.lock`` (``flock``; released when the process dies, however it dies).

    A second holder fails at once with a :class:`ConfigError` naming the process that holds it. The lock file is
    removed on leaving, so an emptied ``work`` folder can be deleted."""
    import fcntl

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    lock = work / ".lock"
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise ConfigError(f"{work}: another thor2-train process (pid {holder}) is training {what} into this "
                              f"library_dir right now; wait for it to finish (or stop it), or use another "
                              f"library_dir") from None
        except OSError as e:  # a file system without locks (some network mounts): train unlocked, say so
            log.warning("%s: cannot lock (%s); two runs on this library_dir at once would write the same "
                        "checkpoint", lock, e)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        try:
            yield lock
        finally:
            with contextlib.suppress(OSError):
                lock.unlink()
    finally:
        os.close(fd)


def checkpoint_epoch(path: str | Path) -> int | None:
    """The number of finished epochs recorded in a Lightning checkpoint (``epoch + 1``), or None when the file
    cannot be read. Memory-maps the file, so the tensors are not read."""
    try:
        ckpt = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
        return int(ckpt["epoch"]) + 1
    except Exception:  # a torn or foreign file: the caller only reports, Lightning's load raises properly
        return None
