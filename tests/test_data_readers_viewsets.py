"""View sets of spec §5.1 (front / side / top), their CPython-set iteration order (§5.2) and the sample order."""

from __future__ import annotations

import platform

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from thor2exp.data.viewsets import (REFERENCE_AZIMUTHS, REFERENCE_POLARS, ViewSet, in_view_set, sample_keys,
                                    view_set)
from thor2exp.errors import ConfigError

cpython_only = pytest.mark.skipif(platform.python_implementation() != "CPython",
                                  reason="the reference order is CPython's set order")


def test_spec_counts_on_the_reference_grid():
    counts = {name: (len(view_set(name).azimuths), len(view_set(name).polars), len(view_set(name)))
              for name in ("front", "side", "top", "all")}
    assert counts == {"front": (42, 21, 882), "side": (42, 21, 882), "top": (72, 18, 1296), "all": (72, 33, 2376)}


def test_inclusive_bounds_of_the_spec_table():
    front, side, top = view_set("front"), view_set("side"), view_set("top")
    assert front.azimuths[:11] == tuple(range(0, 55, 5)) and 50 in front.azimuths and 55 not in front.azimuths
    assert {130, 230, 310, 355} <= set(front.azimuths) and not {125, 235, 305} & set(front.azimuths)
    assert front.polars == tuple(range(40, 145, 5))
    assert {40, 140, 220, 320} <= set(side.azimuths) and not {35, 145, 215, 325} & set(side.azimuths)
    assert side.polars == front.polars
    assert top.azimuths == REFERENCE_AZIMUTHS
    assert top.polars == (10, 15, 20, 25, 30, 35, 40, 45, 50, 130, 135, 140, 145, 150, 155, 160, 165, 170)
    # the poles are in no set; top skips the band between its two caps
    assert not {0, 5, 55, 125, 175, 180} & set(top.polars)
    assert not {0, 5, 175, 180} & set(view_set("all").polars) and len(view_set("all").polars) == 33


def test_predicate_matches_the_sets_on_the_full_grid():
    for name in ("front", "side", "top", "all"):
        vs = view_set(name)
        members = {(a, b) for a in REFERENCE_AZIMUTHS for b in REFERENCE_POLARS if in_view_set(name, a, b)}
        assert members == set(vs.pairs())
        assert all(vs.contains(a, b) for a, b in members)
    assert not view_set("front").contains(55, 90) and view_set("side").contains(55, 90)


def test_coarser_grid_counts_by_brute_force():
    az10, po10 = range(0, 360, 10), range(0, 181, 10)
    front = view_set("front", az10, po10)
    # a: 0..50 (6) + 130..230 (11) + 310..350 (5); b: 40..140 (11)
    assert (len(front.azimuths), len(front.polars)) == (22, 11)
    top = view_set("top", az10, po10)
    assert top.polars == (10, 20, 30, 40, 50, 130, 140, 150, 160, 170) and len(top) == 360
    az15 = range(0, 360, 15)
    side = view_set("side", az15, range(0, 181, 15))
    assert side.azimuths == (45, 60, 75, 90, 105, 120, 135, 225, 240, 255, 270, 285, 300, 315)
    assert side.polars == (45, 60, 75, 90, 105, 120, 135)


@settings(max_examples=25, deadline=None)
@given(step=st.sampled_from([5, 10, 15, 20, 30, 45, 90]), name=st.sampled_from(["front", "side", "top", "all"]),
       order=st.sampled_from(["sorted", "reference"]))
def test_any_grid_gives_the_predicate_set_in_either_order(step, name, order):
    az, po = range(0, 360, step), range(0, 181, step)
    vs = view_set(name, az, po, order=order)
    expected = {(a, b) for a in az for b in po if in_view_set(name, a, b)}
    assert set(vs.pairs()) == expected
    assert len(vs.pairs()) == len(expected)  # no duplicates
    if order == "sorted":
        assert list(vs.azimuths) == sorted(vs.azimuths) and list(vs.polars) == sorted(vs.polars)


@cpython_only
def test_reference_order_examples_of_spec_5_2():
    assert view_set("all", order="reference").azimuths[:6] == (0, 260, 5, 265, 10, 270)
    assert view_set("all", order="reference").polars[:5] == (130, 135, 10, 140, 15)
    assert view_set("front", order="reference").azimuths[:4] == (0, 130, 5, 135)


@cpython_only
def test_reference_order_equals_the_reference_trainer_expressions():
    # The lists exactly as training/trainMLPLibrary.py writes them (range upper bounds exclusive).
    ref = {
        "front": ([i for i in range(0, 55, 5)] + [i for i in range(130, 235, 5)] + [i for i in range(310, 360, 5)],
                  [], [i for i in range(40, 145, 5)], []),
        "side": ([i for i in range(40, 145, 5)] + [i for i in range(220, 325, 5)], [],
                 [i for i in range(40, 145, 5)], []),
        "top": ([i for i in range(0, 360, 5)], [], [i for i in range(0, 55, 5)] + [i for i in range(130, 185, 5)],
                [0, 5, 175, 180]),
        "all": ([i for i in range(0, 360, 5)], [], [i for i in range(0, 185, 5)], [0, 5, 175, 180]),
    }
    for name, (cam_a, a_rm, cam_b, b_rm) in ref.items():
        vs = view_set(name, order="reference")
        assert vs.azimuths == tuple(list(set(cam_a) - set(a_rm))), name
        assert vs.polars == tuple(list(set(cam_b) - set(b_rm))), name


def test_reference_order_is_not_sorted_but_same_members():
    for name in ("front", "side", "top", "all"):
        s, r = view_set(name), view_set(name, order="reference")
        assert sorted(r.azimuths) == list(s.azimuths) and sorted(r.polars) == list(s.polars)
    assert view_set("all", order="reference").azimuths != view_set("all").azimuths


def test_pairs_are_polar_major_and_restrict_keeps_order():
    vs = view_set("top", order="reference")
    pairs = vs.pairs()
    assert pairs[0] == (vs.azimuths[0], vs.polars[0]) and pairs[1] == (vs.azimuths[1], vs.polars[0])
    sub = vs.restrict(azimuths=range(0, 360, 10), polars=(10, 170, 135))
    assert sub.azimuths == tuple(a for a in vs.azimuths if a % 10 == 0)
    assert sub.polars == tuple(b for b in vs.polars if b in (10, 170, 135))


def test_sample_keys_follow_object_b_a_flip_order():
    vs = ViewSet("x", azimuths=(0, 90), polars=(40, 50))
    keys = sample_keys(vs, ["mug", "bowl"])
    assert len(keys) == 2 * 2 * 2 * 4
    assert keys[:5] == [("mug", 0, 40, 0), ("mug", 0, 40, 1), ("mug", 0, 40, 2), ("mug", 0, 40, 3), ("mug", 90, 40, 0)]
    assert keys[8] == ("mug", 0, 50, 0) and keys[16] == ("bowl", 0, 40, 0)
    assert len(sample_keys(view_set("front"), ["a"])) == 3528  # the ×4 column of the spec table


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="bottom"), "unknown set"),
    (dict(name="front", order="random"), "order"),
    (dict(name="front", azimuths=[0, 2.5]), "whole degrees"),
    (dict(name="front", azimuths=[0, 360]), r"\[0, 360\)"),
    (dict(name="top", polars=[0, 190]), r"\[0, 180\]"),
    (dict(name="top", polars=[10, 10]), "duplicates"),
])
def test_bad_view_set_arguments(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        view_set(**kwargs)


def test_bad_flip():
    with pytest.raises(ConfigError, match="flips"):
        sample_keys(view_set("front"), ["a"], flips=(0, 4))
