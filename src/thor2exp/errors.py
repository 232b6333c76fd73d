"""Typed failures shared by every stage.

Three families:

* :class:`ConfigError`: a bad parameter or config key. The message names the key and the fix.
* :class:`DatasetError`: a missing, corrupt or malformed input file. The message names the path and what
  was expected there.
* :class:`DiskFullError`: a write failed because the file system is full or over quota. It names the path; the
  apps add the config key that chose the folder (:func:`is_disk_full`, :func:`disk_full_as_error`).
* :class:`ObjectSkip` and its subclasses: one object of a frame cannot be described (empty mask, no valid
  depth, too few points, longer than the slicing range, ...). Callers catch exactly these, count them with a
  :class:`SkipCounter` and report the counts at the end of a run; nothing is dropped silently.
"""

from __future__ import annotations

import errno
import re
import shutil
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, Mapping


class Thor2Error(Exception):
    """Base class of every error raised on purpose by thor2exp."""


class ConfigError(Thor2Error, ValueError):
    """A parameter or config key is invalid. The message says which key and how to fix it."""


class DatasetError(Thor2Error):
    """An input file or folder is missing, corrupt or malformed.

    Parameters
    ----------
    path:
        The offending file or folder.
    problem:
        What is wrong and what was expected, e.g. ``"missing; expected <root>/<video>/images/"``.
    """

    def __init__(self, path: Any, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):  # so the error survives a trip back from a worker process
        return (type(self), (self.path, self.problem))


class CacheError(Thor2Error):
    """A cache entry cannot be written or read (corrupt entries are recomputed, not raised)."""


class DiskFullError(Thor2Error):
    """A write failed because the file system is full (``ENOSPC``), over quota (``EDQUOT``) or wrote short.

    Parameters
    ----------
    path:
        The file or folder being written (the final name, not a temporary one).
    key:
        The config key that chose the folder (``cache_dir``, ``paths.output_root``, ...), when known; the apps
        fill it in (``thor2exp.cli.run_app``) from the path. Without one the message says "the output folder".
    """

    def __init__(self, path: Any, key: str | None = None):
        self.path = str(path)
        self.key = key
        super().__init__(f"disk full while writing {self.path}: free space or point "
                         f"{key or 'the output folder'} elsewhere")

    def __reduce__(self):  # so the error survives a trip back from a worker process
        return (type(self), (self.path, self.key))


#: numpy's ``ndarray.tofile`` (and so ``np.save`` to a file) reports a short ``fwrite`` as an ``OSError`` without
#: an errno: "114688 requested and 79840 written". On a regular file a short write means the disk (or quota) is full.
_SHORT_WRITE = re.compile(r"\d+ requested and \d+ written")
_FULL_ERRNOS = frozenset(e for e in (errno.ENOSPC, getattr(errno, "EDQUOT", None)) if e is not None)


def is_disk_full(exc: BaseException) -> bool:
    """True for an ``OSError`` that says the disk is full: errno ``ENOSPC`` / ``EDQUOT``, numpy's short-write
    message, or a ``shutil.Error`` (``copytree``) whose collected failures include one of these."""
    if isinstance(exc, DiskFullError):
        return True
    if not isinstance(exc, OSError):
        return False
    if exc.errno in _FULL_ERRNOS:
        return True
    if exc.errno is None and exc.args and isinstance(exc.args[0], str) and _SHORT_WRITE.fullmatch(exc.args[0]):
        return True
    if isinstance(exc, shutil.Error) and exc.args and isinstance(exc.args[0], list):
        texts = [str(row[-1]) for row in exc.args[0] if isinstance(row, (tuple, list)) and row]
        return any(f"[Errno {e}]" in t for t in texts for e in _FULL_ERRNOS)
    return False


@contextmanager
def disk_full_as_error(path: Any) -> Iterator[None]:
    """Turn a disk-full ``OSError`` raised inside the block into a :class:`DiskFullError` naming ``path`` (other
    errors pass unchanged; a nested block's DiskFullError is renamed to this, outer, path). The writer's own
    ``except`` / ``finally`` still removes its temporary files."""
    try:
        yield
    except DiskFullError as e:  # from a nested writer: name the outer (final) path, e.g. the unit, not its file
        raise DiskFullError(path, e.key) from e
    except OSError as e:
        if is_disk_full(e):
            raise DiskFullError(path) from e
        raise


class ObjectSkip(Thor2Error):
    """One object cannot be turned into a descriptor. Counted per :attr:`reason`, never silently dropped.

    Subclasses set :attr:`reason`, a short stable snake_case code used as the counter key.
    """

    reason: str = "object_skip"

    def __init__(self, message: str, **context: Any):
        self.message = message
        self.context = dict(context)
        detail = ", ".join(f"{k}={v}" for k, v in sorted(self.context.items()))
        super().__init__(f"[{self.reason}] {message}" + (f" ({detail})" if detail else ""))

    def __reduce__(self):  # keep the type, message and context across process pools
        return (_rebuild_skip, (type(self), self.message, self.context))


def _rebuild_skip(cls: type, message: str, context: dict) -> "ObjectSkip":
    return cls(message, **context)


class EmptyMask(ObjectSkip):
    """The instance mask selects no pixel."""

    reason = "empty_mask"


class NoValidDepth(ObjectSkip):
    """Every masked pixel has invalid depth (0, NaN, or outside the depth window)."""

    reason = "no_valid_depth"


class TooFewPoints(ObjectSkip):
    """Fewer points than a filter or a geometric step needs (outlier filter, convex hull, ...)."""

    reason = "too_few_points"


class ExtentOverflow(ObjectSkip):
    """The object is longer than the slicing / rasterisation range (THOR: x > 0.75 scaled after the tilt)."""

    reason = "extent_overflow"


class RasterOverflow(ObjectSkip):
    """The footprint does not fit the 224 x 224 view-normalisation raster (extent >= 0.9 units)."""

    reason = "raster_overflow"


class EmptyDiagram(ObjectSkip):
    """Every persistence pair of a slice was removed by the test-time persistence filter."""

    reason = "empty_diagram"


class DegenerateGeometry(ObjectSkip):
    """The points are degenerate for a geometric step (coplanar / collinear for the convex hull, ...)."""

    reason = "degenerate_geometry"


class DegenerateFlow(ObjectSkip):
    """THOR's curvature "flow" rule (spec §6.4 step 21) gave NaN for a kept face (repeated coordinates on a line of
    the face), so the model-set choice is undefined; THOR would silently take (front, side)."""

    reason = "degenerate_flow"


class CorruptInput(ObjectSkip):
    """A frame file of this object could not be decoded (counted per object when a reader is lenient)."""

    reason = "corrupt_input"


class UnknownClass(ObjectSkip):
    """An instance's class name is not in the model's class list and no alias maps it."""

    reason = "unknown_class"


@dataclass
class SkipCounter:
    """Counts skipped objects per reason (and optionally per tag such as class or condition).

    >>> c = SkipCounter(); c.add(TooFewPoints("x")); c.total
    1
    """

    by_reason: Counter = field(default_factory=Counter)
    by_tag: dict[str, Counter] = field(default_factory=dict)
    examples: dict[str, str] = field(default_factory=dict)

    def add(self, skip: ObjectSkip | str, **tags: Any) -> None:
        reason = skip if isinstance(skip, str) else skip.reason
        self.by_reason[reason] += 1
        if not isinstance(skip, str) and reason not in self.examples:
            self.examples[reason] = str(skip)
        for name, value in tags.items():
            self.by_tag.setdefault(name, Counter())[(reason, str(value))] += 1

    def merge(self, other: "SkipCounter") -> "SkipCounter":
        self.by_reason.update(other.by_reason)
        for name, counts in other.by_tag.items():
            self.by_tag.setdefault(name, Counter()).update(counts)
        for reason, ex in other.examples.items():
            self.examples.setdefault(reason, ex)
        return self

    @property
    def total(self) -> int:
        return int(sum(self.by_reason.values()))

    def to_dict(self) -> dict[str, Any]:
        return {
            "total": self.total,
            "by_reason": dict(sorted(self.by_reason.items())),
            "by_tag": {
                name: {f"{r}|{v}": n for (r, v), n in sorted(c.items())} for name, c in sorted(self.by_tag.items())
            },
            "examples": dict(sorted(self.examples.items())),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SkipCounter":
        out = cls()
        out.by_reason.update(d.get("by_reason", {}))
        for name, flat in d.get("by_tag", {}).items():
            c = Counter()
            for key, n in flat.items():
                r, _, v = key.partition("|")
                c[(r, v)] = n
            out.by_tag[name] = c
        out.examples.update(d.get("examples", {}))
        return out

    def summary(self) -> str:
        if not self.total:
            return "skipped objects: 0"
        parts = ", ".join(f"{r}={n}" for r, n in sorted(self.by_reason.items()))
        return f"skipped objects: {self.total} ({parts})"


def require_keys(mapping: Mapping[str, Any], allowed: Iterable[str], where: str) -> None:
    """Raise :class:`ConfigError` naming every key of ``mapping`` not in ``allowed`` (typos must fail)."""
    allowed = set(allowed)
    bad = sorted(set(mapping) - allowed)
    if bad:
        raise ConfigError(
            f"{where}: unknown key(s) {bad}; allowed keys are {sorted(allowed)}. Check the spelling in your config."
        )
