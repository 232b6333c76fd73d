"""What ``thor2-train`` / ``thor2-vit`` print while Lightning trains: its boilerplate silenced, one progress bar.

* :func:`quiet_lightning` (a context manager around our ``Trainer`` calls) raises the level of Lightning's
  ``rank_zero`` loggers to WARNING (no "GPU available", "TPU available", the litlogger tip, "Restoring states",
  "`Trainer.fit` stopped") and ignores, by message, the warnings that are boilerplate for how we use Lightning
  (:data:`BOILERPLATE_WARNINGS`). Every other warning still shows, once per place (Python's default). Both are
  restored on leaving; nothing is changed outside the block.
* :class:`ModelsBar` is the one progress bar of a training stage: it counts models, and moves by fractions of a
  model as epochs finish (a group of six models at epoch 50 of 100 counts 3); :func:`epoch_progress` is the
  Lightning callback that reports a group's epochs to it (directly, or through a queue from a worker process).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import warnings
from typing import Any, Callable, Hashable, Iterator

__all__ = ["BOILERPLATE_WARNINGS", "LIGHTNING_INFO_LOGGERS", "quiet_lightning", "ModelsBar", "epoch_progress"]

#: Lightning's loggers of ``rank_zero_info`` lines (fabric's and pytorch's) and of "Received SIGTERM".
LIGHTNING_INFO_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero",
                          "lightning.pytorch.trainer.connectors.signal_connector")

#: Warnings (regular expressions matched against the start of the message) that say nothing to our users:
#: torch's pytree deprecation raised inside Lightning, hints about logging intervals and loader workers
#: (our batches are single gathers from memory maps; num_workers=0 is the fast setting, docs/cache.md).
BOILERPLATE_WARNINGS = (
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
    r"The number of training batches \(\d+\) is smaller than the logging interval",
    r"The '\w+_dataloader' does not have many workers",
    r"The '\w+_dataloader' has `shuffle=True`",
    r"Consider setting `persistent_workers=True`",
)


@contextlib.contextmanager
def quiet_lightning() -> Iterator[None]:
    """Silence Lightning's boilerplate inside the block (module doc)."""
    loggers = [logging.getLogger(n) for n in LIGHTNING_INFO_LOGGERS]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    try:
        with warnings.catch_warnings():
            for pattern in BOILERPLATE_WARNINGS:
                warnings.filterwarnings("ignore", message=pattern)
            yield
    finally:
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


class ModelsBar:
    """The models bar (module doc). ``report(group, done_epochs, max_epochs)`` sets a group's share absolutely,
    so repeated or late reports never count twice. ``enabled=False`` draws nothing (``progress=false``)."""

    def __init__(self, total: int, sizes: dict[Hashable, int], enabled: bool = True, desc: str = "models"):
        self.sizes = dict(sizes)
        self.share: dict[Hashable, float] = {}
        self._lock = threading.Lock()
        self.bar = None
        if enabled:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, desc=desc, unit="model", position=0, leave=True,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.0f} models "
                                       "[{elapsed}<{remaining}]")

    def report(self, group: Hashable, done_epochs: int, max_epochs: int) -> None:
        frac = min(1.0, max(0.0, done_epochs / max(1, max_epochs)))
        with self._lock:
            self.share[group] = self.sizes.get(group, 0) * frac
            if self.bar is not None:
                self.bar.n = sum(self.share.values())
                self.bar.refresh()

    def finish(self, group: Hashable) -> None:
        self.report(group, 1, 1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def epoch_progress(report: Callable[[int, int], Any]):
    """Lightning callback: ``report(done_epochs, max_epochs)`` at the start (a resumed fit starts with epochs
    done) and after every training epoch."""
    import lightning as L

    class EpochProgress(L.Callback):
        def on_train_start(self, trainer, pl_module) -> None:
            report(int(trainer.current_epoch), int(trainer.max_epochs))

        def on_train_epoch_end(self, trainer, pl_module) -> None:
            report(int(trainer.current_epoch) + 1, int(trainer.max_epochs))

    return EpochProgress()
