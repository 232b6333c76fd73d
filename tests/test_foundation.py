"""Foundation: typed errors, skip counting, stable hashes, run info, intrinsics."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from thor2exp.camera import Intrinsics
from thor2exp.errors import ConfigError, DatasetError, SkipCounter, TooFewPoints, EmptyMask, require_keys
from thor2exp.hashing import canonical_json, stable_hash
from thor2exp.runinfo import write_run_info


def test_skip_counter_counts_and_round_trips():
    c = SkipCounter()
    c.add(TooFewPoints("only 3 points", n=3), cls="mug")
    c.add(EmptyMask("no pixels"), cls="bowl")
    c.add(TooFewPoints("only 5 points", n=5), cls="mug")
    assert c.total == 3
    assert c.by_reason == {"too_few_points": 2, "empty_mask": 1}
    back = SkipCounter.from_dict(json.loads(json.dumps(c.to_dict())))
    assert back.to_dict() == c.to_dict()
    assert "too_few_points=2" in c.summary()


def test_dataset_error_names_path():
    e = DatasetError("/x/y.png", "missing; expected a depth image")
    assert "/x/y.png" in str(e) and "expected" in str(e)


def test_require_keys_rejects_typos():
    require_keys({"eps": 1}, ["eps", "min_samples"], "colornet")
    with pytest.raises(ConfigError, match="epss"):
        require_keys({"epss": 1}, ["eps", "min_samples"], "colornet")


def test_stable_hash_is_order_and_type_stable():
    a = stable_hash({"a": 1, "b": [0.1, 2]})
    b = stable_hash({"b": [0.1, 2], "a": 1})
    assert a == b
    assert stable_hash({"a": 1.0}) != stable_hash({"a": 1.0000000001})
    assert stable_hash(np.arange(3)) == stable_hash(np.arange(3))
    assert canonical_json(-0.0) != canonical_json(0.0)


def test_optional_fields_keep_old_keys():
    """A KEY_OPTIONAL_FIELDS field at its default is left out of cache keys and descriptor keys (keys made before
    it existed stay valid); another value enters them. view.occlusion_flip is never in the descriptor key (test
    time only), so a library trained with the default fits an evaluation without the flip."""
    import dataclasses

    from thor2exp.cache.core import jsonable
    from thor2exp.describe import DescribeParams
    from thor2exp.descriptors import DescriptorParams, Tops2Params
    from thor2exp.eval.library import descriptor_key_of
    from thor2exp.geometry import ViewParams

    @dataclasses.dataclass(frozen=True)
    class Old:
        a: int = 1

    @dataclasses.dataclass(frozen=True)
    class New:
        KEY_OPTIONAL_FIELDS = ("b",)
        a: int = 1
        b: str = "x"

    assert canonical_json(New()) == canonical_json(Old()) and canonical_json(New(b="y")) != canonical_json(Old())
    assert "delta" not in canonical_json(Tops2Params()) and "identity" in canonical_json(Tops2Params(delta="identity"))
    old = jsonable(DescribeParams())
    del old["view"]["occlusion_flip"], old["descriptors"]["tops2"]["delta"]  # as written before the fields existed
    key = descriptor_key_of(old)
    assert descriptor_key_of(jsonable(DescribeParams())) == key
    assert descriptor_key_of(jsonable(DescribeParams(view=ViewParams(occlusion_flip=False)))) == key
    assert descriptor_key_of(jsonable(DescribeParams(
        descriptors=DescriptorParams(tops2=Tops2Params(delta="identity"))))) != key
    assert descriptor_key_of(jsonable(DescribeParams(view=ViewParams(scale=2.0)))) != key


def test_intrinsics_backproject_and_validation():
    k = Intrinsics.uwis()
    p = k.backproject(np.array([k.cy]), np.array([k.cx + k.fx]), np.array([2.0]))
    np.testing.assert_allclose(p, [[2.0, 0.0, 2.0]])
    f = Intrinsics.from_hfov(800, 600, 40.0)
    assert abs(f.fx - 1099.0) < 1.0
    with pytest.raises(ConfigError):
        Intrinsics(0, 1, 0, 0, 10, 10)


def test_run_info_records_config_versions_git(tmp_path):
    p = write_run_info(tmp_path, {"seed": 0})
    info = json.loads(p.read_text())
    assert info["config"] == {"seed": 0}
    assert info["versions"]["numpy"] == np.__version__
    assert "commit" in info["git"]


@dataclass(frozen=True)
class Inner:
    pitch: float = 0.025
    rng: tuple[float, float] = (-0.025, 0.775)


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    layers: int = 7
    mode: str | None = None


def test_build_params_strict_nested_and_round_trip():
    from thor2exp.config import build_params, params_to_dict

    p = build_params(Outer, {"inner": {"pitch": 1, "rng": [0, 1]}, "layers": 3})
    assert p == Outer(Inner(1.0, (0, 1)), 3)
    assert isinstance(p.inner.pitch, float) and isinstance(p.inner.rng, tuple)
    assert build_params(Outer, params_to_dict(p)) == p
    with pytest.raises(ConfigError, match=r"outer\.inner.*pitchh"):
        build_params(Outer, {"inner": {"pitchh": 1}}, "outer")


def test_errors_survive_process_boundaries():
    import pickle  # only to emulate multiprocessing's transport; never used for files

    e = pickle.loads(pickle.dumps(DatasetError("/a/b.png", "corrupt")))
    assert isinstance(e, DatasetError) and e.path == "/a/b.png" and e.problem == "corrupt"
    s = pickle.loads(pickle.dumps(TooFewPoints("only 3", n=3)))
    assert isinstance(s, TooFewPoints) and s.context == {"n": 3} and str(s) == str(TooFewPoints("only 3", n=3))
