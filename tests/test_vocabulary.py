"""Issue 9, one vocabulary: ``features`` (tops | tops2) and ``descriptor`` (the descriptor parameters) in the
DataModules and their configs, ``layers`` = L of X_L (1-based), ``EvalRecord.view`` a ViewFacts, and X_L
assembled by one function (thor2exp.descriptors.layer_features) that every caller uses."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest
import yaml

import thor2exp.data.datamodules as dmod
import thor2exp.describe as describe_mod
import thor2exp.descriptors.features as feat_mod
from thor2exp.descriptors import layer_features, tops2_vector, tops_vector

CONF = Path(__file__).resolve().parents[1] / "conf"


@pytest.mark.parametrize("cls, yaml_name", [(dmod.SyntheticLibraryDataModule, "library"),
                                            (dmod.EvalDataModule, "eval")])
def test_datamodule_arguments_and_configs_speak_one_vocabulary(cls, yaml_name):
    args = set(inspect.signature(cls.__init__).parameters) - {"self"}
    assert "descriptor" in args and "describe" not in args
    if cls is dmod.SyntheticLibraryDataModule:
        assert "features" in args
    keys = set(yaml.safe_load((CONF / "datamodule" / f"{yaml_name}.yaml").read_text())) - {"_target_", "_recursive_"}
    assert keys <= args and "describe" not in keys
    assert yaml.safe_load((CONF / "datamodule" / f"{yaml_name}.yaml").read_text())["descriptor"] == "${descriptor}"


def test_the_library_datamodule_takes_features_and_descriptor(tmp_path):
    from thor2exp.describe import DescribeParams
    from thor2exp.errors import ConfigError

    dm = dmod.SyntheticLibraryDataModule(str(tmp_path), str(tmp_path / "c"), features="tops", layers=3,
                                         descriptor={"descriptors": {"max_layers": 6}})
    assert dm.features == "tops" and isinstance(dm.descriptor, DescribeParams)
    assert dm.descriptor.descriptors.max_layers == 6 and dm.layers == 3
    with pytest.raises(ConfigError, match="features='tops3'"):
        dmod.SyntheticLibraryDataModule(str(tmp_path), str(tmp_path / "c"), features="tops3")


def test_eval_records_hold_view_facts(tmp_path):
    from test_datamodules import make_scene_tree
    from thor2exp.geometry import ViewFacts

    make_scene_tree(tmp_path / "uwis", videos=(41,), frames=2)  # frame 1 is corrupt
    dm = dmod.EvalDataModule({"_target_": "uwis", "root": str(tmp_path / "uwis"), "aliases": {"mug_3": "mug"}},
                             str(tmp_path / "cache"), colornet=None)
    dm.prepare_data()
    dm.setup("test")
    assert dm.records and all(isinstance(r.view, ViewFacts) for r in dm.records)


def test_every_x_l_caller_goes_through_layer_features(monkeypatch, rng):
    calls = []
    real = feat_mod.layer_features

    def spy(*a, **k):
        calls.append(k.get("features", a[3] if len(a) > 3 else "tops"))
        return real(*a, **k)

    for mod in (feat_mod, describe_mod, dmod):
        if hasattr(mod, "layer_features"):
            monkeypatch.setattr(mod, "layer_features", spy)
    imgs, emb = rng.random((5, 32, 32)), rng.random((5, 3, 31))
    v1, v2 = tops_vector(imgs, 7), tops2_vector(imgs, emb, 7)
    assert calls == ["tops", "tops2"]
    od = describe_mod.ObjectDescriptor(0, np.concatenate([imgs, np.ones((2, 32, 32))]),
                                       np.concatenate([emb, np.zeros((2, 3, 31))]), 5, False, None)
    np.testing.assert_array_equal(od.tops(), v1)
    np.testing.assert_array_equal(od.tops2(), v2)
    assert calls[2:] == ["tops", "tops2"]
    batch = layer_features(np.stack([imgs, imgs[::-1]]), 7, np.stack([emb, emb[::-1]]), "tops2", dtype=np.float64)
    np.testing.assert_array_equal(batch[0], v2)
    np.testing.assert_array_equal(batch[1], tops2_vector(imgs[::-1], emb[::-1], 7))
    from thor2exp.cache import ChunkedArray

    ds = dmod.EvalDataset(ChunkedArray([np.stack([imgs, imgs]).astype(np.float32)]), None, np.zeros(2, np.int64),
                          layers=3)
    calls.clear()
    out = ds.__getitems__([1])
    assert calls == ["tops"] and out["tops"].shape == (1, 3 * 1024)
    np.testing.assert_array_equal(out["tops"].numpy()[0], v1[:3 * 1024].astype(np.float32))
