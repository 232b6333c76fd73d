"""The training view sets ("model sets") front / side / top of spec §5.1, their iteration order (§5.2) and the
training sample order (object × b × a × flip).

Bounds are inclusive and exactly those of the spec §5.1 table (angles in degrees, azimuth a, polar b):

=====  ================================  ======================
set    azimuth a                         polar b
=====  ================================  ======================
front  0–50 ∪ 130–230 ∪ 310–355          40–140
side   40–140 ∪ 220–320                  40–140
top    all (0–355)                       10–50 ∪ 130–170
all    all (0–355)                       10–170
=====  ================================  ======================

With the reference 5° grid that gives front 42 × 21 = 882, side 882, top 72 × 18 = 1296, all 72 × 33 = 2376 views.
A coarser (or any) grid works too: the set is the grid's angles inside the bounds.

Order. ``order="sorted"`` iterates ascending angles. ``order="reference"`` reproduces the authors' trainer
(``training/trainMLPLibrary.py``), which builds ``cam_a`` / ``cam_b`` as ascending Python lists of the set's raw
ranges (top and all include the poles b = 0, 5, 175, 180 in ``cam_b``) and iterates
``list(set(cam) - set(remove))`` with ``remove = [0, 5, 175, 180]`` for b of top / all and ``[]`` otherwise.
That is CPython hash-slot order: deterministic for small ints, but not sorted (a (all) = 0, 260, 5, 265, ...).
It depends on how the set's table grew, so we do not emulate it: the same expression is evaluated by CPython at
run time. On a grid that contains the poles (the full 0–180 polar grid of the renderer's view sphere) this is
bit-for-bit the reference order; the sample order fixes which samples land in the seeded 80/20 split (§5.2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

from ..errors import ConfigError

__all__ = [
    "VIEW_SET_NAMES",
    "REFERENCE_AZIMUTHS",
    "REFERENCE_POLARS",
    "TRAINING_FLIPS",
    "ViewSet",
    "view_set",
    "in_view_set",
    "sample_keys",
]

#: Names accepted by :func:`view_set`.
VIEW_SET_NAMES = ("front", "side", "top", "all")
#: Azimuths of the reference view sphere used downstream (a = 360 duplicates 0 and is dropped), spec §1.2.
REFERENCE_AZIMUTHS = tuple(range(0, 360, 5))
#: Polar angles rendered by the reference (0 ... 180); b ∈ {0, 5, 175, 180} are removed by every set, spec §1.2.
REFERENCE_POLARS = tuple(range(0, 185, 5))
#: The four training flip augmentations of spec §4.1 step 3: 0 identity, 1 flipX, 2 flipY, 3 flipX∘flipY.
TRAINING_FLIPS = (0, 1, 2, 3)

# Inclusive (lo, hi) intervals per set. "raw_b" is what the reference puts into cam_b before removing the poles.
_A_BOUNDS = {
    "front": ((0, 50), (130, 230), (310, 355)),
    "side": ((40, 140), (220, 320)),
    "top": ((0, 355),),
    "all": ((0, 355),),
}
_B_BOUNDS = {
    "front": ((40, 140),),
    "side": ((40, 140),),
    "top": ((10, 50), (130, 170)),
    "all": ((10, 170),),
}
_B_RAW = {
    "front": ((40, 140),),
    "side": ((40, 140),),
    "top": ((0, 50), (130, 180)),
    "all": ((0, 180),),
}
_B_REMOVE = {"front": [], "side": [], "top": [0, 5, 175, 180], "all": [0, 5, 175, 180]}


def _inside(x: float, bounds: Sequence[tuple[int, int]]) -> bool:
    return any(lo <= x <= hi for lo, hi in bounds)


def in_view_set(name: str, azimuth: float, polar: float) -> bool:
    """Predicate of spec §5.1: is view (azimuth, polar) (degrees, azimuth in [0, 360)) in set ``name``?"""
    _check_name(name)
    return _inside(azimuth, _A_BOUNDS[name]) and _inside(polar, _B_BOUNDS[name])


def _check_name(name: str) -> None:
    if name not in VIEW_SET_NAMES:
        raise ConfigError(f"view_set: unknown set {name!r}; choose one of {list(VIEW_SET_NAMES)}")


@dataclass(frozen=True)
class ViewSet:
    """A view set: its azimuths and polars in iteration order. Views = every (a, b) pair.

    Attributes
    ----------
    name: ``front`` | ``side`` | ``top`` | ``all``.
    azimuths, polars: angles in degrees, in the iteration order chosen by ``order``.
    order: ``"sorted"`` or ``"reference"`` (CPython set order, see the module docstring).
    """

    name: str
    azimuths: tuple[int, ...]
    polars: tuple[int, ...]
    order: str = "sorted"

    def __len__(self) -> int:
        return len(self.azimuths) * len(self.polars)

    def contains(self, azimuth: float, polar: float) -> bool:
        """True when (azimuth, polar) is one of this set's views."""
        return azimuth in self.azimuths and polar in self.polars

    def pairs(self) -> list[tuple[int, int]]:
        """Every (azimuth, polar) pair, polar-major as the reference trainer iterates (for b: for a)."""
        return [(a, b) for b in self.polars for a in self.azimuths]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self.pairs())

    def restrict(self, azimuths: Iterable[int], polars: Iterable[int]) -> "ViewSet":
        """The same set limited to the given available angles, keeping the iteration order."""
        A, B = set(azimuths), set(polars)
        return ViewSet(self.name, tuple(a for a in self.azimuths if a in A), tuple(b for b in self.polars if b in B),
                       self.order)


def _as_int_angles(values: Iterable[float], what: str) -> list[int]:
    out = []
    for v in values:
        if float(v) != int(v):
            raise ConfigError(f"view_set: {what} must be whole degrees, got {v!r}")
        out.append(int(v))
    if len(set(out)) != len(out):
        raise ConfigError(f"view_set: {what} contain duplicates {sorted(out)}")
    return sorted(out)


def view_set(name: str, azimuths: Iterable[int] = REFERENCE_AZIMUTHS, polars: Iterable[int] = REFERENCE_POLARS,
             order: str = "sorted") -> ViewSet:
    """The view set ``name`` of spec §5.1 on the given angle grids (degrees).

    ``azimuths`` / ``polars`` are the available grid (default: the reference 5° sphere, polars including the
    poles). ``order="reference"`` evaluates the reference trainer's ``list(set(cam) - set(remove))`` with
    CPython at run time; pass the full polar grid (with the poles) to reproduce it bit for bit.

    >>> len(view_set("front")), len(view_set("side")), len(view_set("top")), len(view_set("all"))
    (882, 882, 1296, 2376)
    >>> view_set("all", order="reference").azimuths[:6]
    (0, 260, 5, 265, 10, 270)
    """
    _check_name(name)
    if order not in ("sorted", "reference"):
        raise ConfigError(f"view_set: order must be 'sorted' or 'reference', got {order!r}")
    a_grid = _as_int_angles(azimuths, "azimuths")
    b_grid = _as_int_angles(polars, "polars")
    bad = [a for a in a_grid if not 0 <= a < 360]
    if bad:
        raise ConfigError(f"view_set: azimuths must lie in [0, 360) (360 duplicates 0), got {bad}")
    bad = [b for b in b_grid if not 0 <= b <= 180]
    if bad:
        raise ConfigError(f"view_set: polars must lie in [0, 180], got {bad}")
    # Ascending candidate lists, as the reference builds them from ascending ranges.
    cam_a = [a for a in a_grid if _inside(a, _A_BOUNDS[name])]
    cam_b = [b for b in b_grid if _inside(b, _B_RAW[name])]
    if order == "reference":
        a_list = list(set(cam_a) - set([]))  # CPython set order, as in training/trainMLPLibrary.py
        b_list = list(set(cam_b) - set(_B_REMOVE[name]))
    else:
        a_list = cam_a
        b_list = [b for b in cam_b if b not in _B_REMOVE[name]]
    # The removal list only knows the 5° poles; the inclusive bounds hold for any grid.
    b_list = [b for b in b_list if _inside(b, _B_BOUNDS[name])]
    return ViewSet(name, tuple(a_list), tuple(b_list), order)


def sample_keys(view_set_: ViewSet, objects: Sequence[str],
                flips: Sequence[int] = TRAINING_FLIPS) -> list[tuple[str, int, int, int]]:
    """Training samples in the reference order (spec §5.2): for object (class order), for b, for a, for flip.

    Returns (object, azimuth, polar, flip) tuples.
    """
    bad = [f for f in flips if f not in TRAINING_FLIPS]
    if bad:
        raise ConfigError(f"flips: {bad} are not training flips; choose from {list(TRAINING_FLIPS)}")
    return [(o, a, b, f) for o in objects for b in view_set_.polars for a in view_set_.azimuths for f in flips]
