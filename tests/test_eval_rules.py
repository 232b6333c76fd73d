"""Rule codes as data: THOR's UW-IS table (compat / corrected) and the derivation from object dimensions."""

from __future__ import annotations

import numpy as np
import pytest

from thor2exp.data.uwis import UWIS_CLASSES
from thor2exp.errors import ConfigError
from thor2exp.eval.decision import RETURN_CODES
from thor2exp.eval.rules import (derive_codes, load_table, procedural_dimensions, resolve_rules, rule_matrix,
                                 shape_codes)


def test_uwis_table_as_published_and_corrected():
    t = load_table("uwis.yaml", "compat")
    assert set(t.codes) == set(UWIS_CLASSES) and t.codes["scissors"] == (14,)
    assert t.codes["mug"] == (0, 11, 21, 31) and t.codes["pitcher_base"] == (11, 21, 31, 4)
    m = rule_matrix(UWIS_CLASSES, t)
    assert not m[UWIS_CLASSES.index("scissors")].any()          # [14] never matches
    c = load_table("uwis.yaml", "corrected")
    assert c.codes["scissors"] == (4,)
    mc = rule_matrix(UWIS_CLASSES, c)
    assert mc[UWIS_CLASSES.index("scissors"), RETURN_CODES.index(4)]
    assert (m != mc).sum() == 1
    with pytest.raises(ConfigError, match="variants"):
        load_table("uwis.yaml", "nope")
    with pytest.raises(ConfigError, match="no entry for class"):
        rule_matrix(("mug", "teapot"), t)


@pytest.mark.parametrize("ext,want", [
    ((1.0, 1.0, 1.0), (0,)),                    # a cube / ball: all faces similar
    ((0.07, 0.07, 0.2), (11, 21, 31)),          # a can: two large similar sides, a smaller top
    ((0.2, 0.2, 0.02), (12, 22, 32)),           # a plate: two small similar rims, a larger face
    ((0.23, 0.11, 0.03), (4,)),                 # a hammer: all different
    ((0.2, 0.033, 0.033), (11, 21, 31)),        # a screwdriver
])
def test_shape_codes(ext, want):
    assert shape_codes(ext) == want
    assert shape_codes(ext[::-1]) == want       # the order of the extents does not matter


def test_derivation_on_the_procedural_objects():
    dims = procedural_dimensions(0)
    r = derive_codes(dims)
    assert len(r.codes) == 16
    want = {"can_red": (11, 21, 31), "bowl_red": (12, 22, 32), "plate_cream": (12, 22, 32), "ball_orange": (0,),
            "hammer": (4,), "screwdriver": (11, 21, 31), "cereal_box_yellow": (4,), "bottle_blue": (11, 21, 31),
            "mug_red": (11, 12, 21, 22, 31, 32)}  # borderline: a1 ≈ a2 ≈ a3 but a1 ≉ a3
    for k, v in want.items():
        assert r.codes[k] == v, k
    # same-shape groups share their codes (identical geometry)
    assert r.codes["can_red"] == r.codes["can_green"] == r.codes["can_blue"]
    # the derived codes are consistent with THOR's cmp3 on the object's own faces: the code of its areas seen
    # with any face first is in the derived set
    from itertools import permutations

    from thor2exp.geometry.facts import cmp3

    for name, (x, y, z) in dims.items():
        for a in permutations((x * y, x * z, y * z)):
            assert cmp3(*a) in r.codes[name], name
    names = tuple(sorted(dims))
    m, rules = resolve_rules({"mode": "auto", "dimensions": "procedural"}, names)   # no table covers them -> derived
    assert rules.source == "derived:procedural(seed=0):tolerance=0.2" and m.shape == (16, len(RETURN_CODES))
    # the default: the extents the model library recorded from its meshes (classes.json); the procedural objects'
    # recorded extents (the renderer's posed_extent) are their procedural dimensions, so the codes are the same
    from thor2exp.render.library import posed_extent
    from thor2exp.render.procedural import procedural_objects

    recorded = {o.name: posed_extent(o.load().vertices, o.load().triangles, o.hpr, o.scale)
                for o in procedural_objects(0)}
    assert recorded == {k: pytest.approx(list(v), abs=1e-6) for k, v in dims.items()}
    m3, rules3 = resolve_rules({"mode": "auto"}, names, library_dimensions=recorded, library_source="lib/classes.json")
    assert rules3.source == "derived:lib/classes.json:tolerance=0.2" and rules3.codes == rules.codes
    assert (m3 == m).all()
    with pytest.raises(ConfigError, match=r"rules.dimensions=library: the model library records no extent for "
                                          r"class\(es\) \['apple_red'\] \(lib/classes.json\)"):
        resolve_rules({"mode": "auto"}, names, library_dimensions={k: v for k, v in recorded.items()
                                                                   if k != "apple_red"},
                      library_source="lib/classes.json")
    m2, rules2 = resolve_rules({"mode": "auto"}, ("mug", "bowl"))   # the UW-IS table covers these
    assert rules2.source == "table:uwis.yaml#compat"
    assert resolve_rules({"mode": "none"}, names) == (None, None)
    with pytest.raises(ConfigError, match="rules.mode"):
        resolve_rules({"mode": "fancy"}, names)
    with pytest.raises(ConfigError, match="rules.tabel"):
        resolve_rules({"tabel": "x"}, names)
