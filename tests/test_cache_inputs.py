"""Issue 9, the cache: a domain-free engine, per-unit input manifests (a changed file recomputes only the units that
read it), keys from resolved parameters (every spelling of a setting shares one entry), strict mode on reused
entries, skipped objects named with their file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from fabricate import make_synthetic_library
from test_datamodules import make_scene_tree
from thor2exp import cache
from thor2exp.cache import KeyInputs, UnitResult, prepare
from thor2exp.data.stages import FrameDescriptorStage, SyntheticDescriptorStage, resolved_dataset_config
from thor2exp.errors import CacheError, DatasetError

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"


def child_env(tmp_path: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["THOR2EXP_OUTPUTS"] = str(tmp_path / "outputs")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


# ----------------------------------------------------------------------------------------------------------
# 1. the engine is domain-free
# ----------------------------------------------------------------------------------------------------------


def test_engine_imports_nothing_from_the_domain_packages(tmp_path):
    code = ("import sys, thor2exp.cache, thor2exp.cache.app\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[:2] in (['thor2exp', 'data'], ['thor2exp', 'geometry'],"
            " ['thor2exp', 'descriptors'], ['thor2exp', 'color'], ['thor2exp', 'render']))\n"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], env=child_env(tmp_path), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    import ast

    domain = ("data", "geometry", "descriptors", "color", "render")
    for p in (SRC / "thor2exp" / "cache").glob("*.py"):  # lazy imports inside functions count too
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                mod = ("." * node.level) + (node.module or "")
                assert not any(mod.startswith(f"..{d}") or mod.startswith(f"thor2exp.{d}") for d in domain), (p, mod)
            elif isinstance(node, ast.Import):
                assert not any(a.name.startswith(f"thor2exp.{d}") for a in node.names for d in domain), p


# ----------------------------------------------------------------------------------------------------------
# 2. per-unit input manifests
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FileStage:
    """Unit i reads in/<i>.txt (its number list) and in/shared.txt (a scale)."""

    root: str
    n: int = 4
    calls: list = field(default_factory=list, compare=False, hash=False)
    name: str = "files"
    version: int = 1

    def key_inputs(self) -> KeyInputs:
        from thor2exp.hashing import file_manifest

        r = Path(self.root)
        return KeyInputs(config={"n": self.n}, shared_inputs=file_manifest([r / "shared.txt"], root=r),
                         unit_inputs={u: file_manifest([r / f"{u}.txt"], root=r) for u in self.units()})

    def units(self) -> list[str]:
        return [f"u{i}" for i in range(self.n)]

    def compute(self, unit: str) -> UnitResult:
        self.calls.append(unit)
        scale = float(Path(self.root, "shared.txt").read_text())
        vals = [float(v) for v in Path(self.root, f"{unit}.txt").read_text().split()]
        return UnitResult(arrays={"x": np.array(vals) * scale})


def _unit_files(entry: Path) -> dict[str, tuple[bytes, int]]:
    return {str(p.relative_to(entry)): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted((entry / "units").rglob("*")) if p.is_file()}


def test_a_changed_input_recomputes_only_the_units_that_read_it(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    (root / "shared.txt").write_text("2")
    for i in range(4):
        (root / f"u{i}.txt").write_text(" ".join(str(i + k) for k in range(3)))
    st = FileStage(str(root))
    r1 = prepare(st, tmp_path / "c", progress=False)
    assert r1.units_computed == 4
    before = _unit_files(r1.path)
    (root / "u2.txt").write_text("7 8 9 10")
    with pytest.raises(CacheError, match=r"u2: input changed: u2\.txt"):
        cache.load(st, tmp_path / "c")  # setup() never serves a unit whose inputs changed
    st.calls.clear()
    r2 = prepare(st, tmp_path / "c", progress=False)
    assert r2.key == r1.key and st.calls == ["u2"] and r2.units_stale == 1 and "u2.txt" in r2.stale["u2"]
    after = _unit_files(r2.path)
    assert {k: v for k, v in after.items() if not k.startswith("units/u2/")} == \
        {k: v for k, v in before.items() if not k.startswith("units/u2/")}
    np.testing.assert_array_equal(cache.load(st, tmp_path / "c").small("x")[-7:], [14, 16, 18, 20, 6, 8, 10])
    (root / "shared.txt").write_text("3")  # every unit reads it
    st.calls.clear()
    assert prepare(st, tmp_path / "c", progress=False).units_stale == 4 and sorted(st.calls) == st.units()


def test_editing_one_view_png_recomputes_one_unit_and_keeps_the_others_byte_identical(tmp_path):
    lib = tmp_path / "lib"
    make_synthetic_library(lib, azimuths=(0, 90, 180, 270), polars=(40, 90, 140), size=(80, 60))
    stage = lambda: SyntheticDescriptorStage(lib, _describe(), view_set="all")
    r1 = prepare(stage(), tmp_path / "cache", progress=False)
    assert r1.units_total == 6 and r1.units_computed == 6
    before = _unit_files(r1.path)
    png = lib / "views" / "blue_slab" / "p090" / "a180_rgb.png"
    img = np.array(Image.open(png))
    img[img.shape[0] // 2, :, 1] ^= 0x10  # a new colour in one row: same size, different content
    Image.fromarray(img).save(png)
    r2 = prepare(stage(), tmp_path / "cache", progress=False)
    assert r2.key == r1.key and r2.units_computed == 1 and r2.units_reused == 5
    assert list(r2.stale) == ["o001_p090"] and "a180_rgb.png" in r2.stale["o001_p090"]
    after = _unit_files(r2.path)
    changed = {k.split("/")[1] for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed == {"o001_p090"}
    # the recomputed unit equals a fresh computation from scratch (descriptor bytes: same function, same inputs)
    fresh = prepare(stage(), tmp_path / "fresh", progress=False)
    for name in ("images", "n_layers", "azimuth"):
        np.testing.assert_array_equal(cache.open_entry(r2.path).small(name), cache.open_entry(fresh.path).small(name))


def _describe():
    from thor2exp.data.datamodules import describe_params

    return describe_params(None)


# ----------------------------------------------------------------------------------------------------------
# 4. keys from resolved parameters: prepare through the app, load through the DataModule as docs/cache.md shows
# ----------------------------------------------------------------------------------------------------------


def test_every_spelling_of_a_dataset_setting_gives_one_key(tmp_path):
    make_scene_tree(tmp_path / "uwis", frames=1)
    short = {"_target_": "uwis", "root": str(tmp_path / "uwis"), "classes": ["mug", "bowl"]}
    import yaml

    full = yaml.safe_load((REPO / "conf" / "dataset" / "uwis.yaml").read_text())
    full.update(root=str(tmp_path / "uwis"), classes=["mug", "bowl"])
    a, b = FrameDescriptorStage(short, _describe()), FrameDescriptorStage(full, _describe())
    assert resolved_dataset_config(a.dataset, a.reader()) == resolved_dataset_config(b.dataset, b.reader())
    assert cache.resolve_entry(a, tmp_path / "c").key == cache.resolve_entry(b, tmp_path / "c").key
    other = FrameDescriptorStage({**short, "classes": ["bowl", "mug"]}, _describe())
    assert cache.resolve_entry(other, tmp_path / "c").key != cache.resolve_entry(a, tmp_path / "c").key


def test_ocid_defaults_spelt_out_or_omitted_share_a_key(tmp_path):
    from fabricate import make_ocid_tree

    fab = make_ocid_tree(tmp_path / "ocid")
    cm = {"YCB10/table/top/cuboid/seq01": {3: "025_mug", 4: "bowl"},
          "YCB10/floor/bottom/curved/seq02": {2: "tomato_soup_can", 3: "024_bowl"}}
    base = {"root": str(tmp_path / "ocid"), "class_map": cm, "intrinsics": fab["intrinsics"].to_dict()}
    a = FrameDescriptorStage({"_target_": "ocid", **base}, _describe())
    b = FrameDescriptorStage({"_target_": "thor2exp.data.ocid.OCIDReader", **base, "depth_units_per_m": 1000,
                              "ignored": [], "subsets": ["YCB10"], "aliases": None, "strict": False}, _describe())
    assert cache.resolve_entry(a, tmp_path / "c").key == cache.resolve_entry(b, tmp_path / "c").key
    c = FrameDescriptorStage({"_target_": "ocid", **base, "depth_units_per_m": 1001}, _describe())
    assert cache.resolve_entry(c, tmp_path / "c").key != cache.resolve_entry(a, tmp_path / "c").key


def test_the_datamodule_finds_the_entry_the_prepare_app_wrote(tmp_path):
    from thor2exp.data.datamodules import EvalDataModule

    make_scene_tree(tmp_path / "uwis", frames=1)
    cmd = [sys.executable, "-c", "from thor2exp.cli import prepare; prepare()", "dataset=uwis",
           f"dataset.root={tmp_path / 'uwis'}", "dataset.classes=[mug,bowl]", f"cache_dir={tmp_path / 'cache'}",
           "~colornet", "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    r = subprocess.run(cmd, env=child_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    written = json.loads((tmp_path / "run" / "prepare_summary.json").read_text())["entries"][-1]["key"]
    dm = EvalDataModule(dataset={"_target_": "uwis", "root": str(tmp_path / "uwis"), "classes": ["mug", "bowl"]},
                        cache_dir=str(tmp_path / "cache"), colornet=None)
    dm.setup("test")  # no prepare_data(): it must find the app's entry
    assert dm.entry.key == written and len(dm.records) > 0
    assert sorted(p.name for p in (tmp_path / "cache" / "frames").iterdir()) == [written]


# ----------------------------------------------------------------------------------------------------------
# 5. strict on a reused entry; 6. skips name the file
# ----------------------------------------------------------------------------------------------------------


def test_strict_rejects_a_reused_entry_with_corrupt_inputs_naming_the_files(tmp_path):
    from thor2exp.data.datamodules import EvalDataModule, SyntheticLibraryDataModule

    make_scene_tree(tmp_path / "uwis", frames=2)  # 176/000001_depth.png is corrupt
    cfg = {"_target_": "uwis", "root": str(tmp_path / "uwis"), "aliases": {"mug_3": "mug"}}
    EvalDataModule(cfg, str(tmp_path / "cache"), colornet=None).prepare_data()  # lenient: counted
    strict = EvalDataModule(cfg, str(tmp_path / "cache"), colornet=None, strict=True)
    with pytest.raises(DatasetError, match=r"176/images/000001_depth\.png.*strict=true"):
        strict.prepare_data()

    lib = tmp_path / "lib"
    make_synthetic_library(lib, azimuths=(0, 90, 180, 270), polars=(40, 140), size=(80, 60))
    bad = lib / "views" / "red_box" / "p040" / "a090_depth.png"
    bad.write_bytes(b"not a png")
    SyntheticLibraryDataModule(str(lib), str(tmp_path / "c2")).prepare_data()
    with pytest.raises(DatasetError, match=r"red_box/p040/a090_depth\.png") as e:
        SyntheticLibraryDataModule(str(lib), str(tmp_path / "c2"), strict=True).prepare_data()
    assert "1 skipped object" in str(e.value)


def test_prepare_summary_names_every_skipped_file(tmp_path):
    make_scene_tree(tmp_path / "uwis", videos=(41, 176), frames=2)
    cmd = [sys.executable, "-c", "from thor2exp.cli import prepare; prepare()", "dataset=uwis",
           f"dataset.root={tmp_path / 'uwis'}", "+dataset.aliases.mug_3=mug", f"cache_dir={tmp_path / 'cache'}",
           "~colornet", "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    r = subprocess.run(cmd, env=child_env(tmp_path), capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((tmp_path / "run" / "prepare_summary.json").read_text())
    objs = s["skipped_objects"]
    assert sum(int(x.get("count", 1)) for x in objs) == s["skipped"]
    assert {x["reason"] for x in objs} == set(s["skipped_by_reason"])
    corrupt = [x for x in objs if x["reason"] == "corrupt_input"]
    assert corrupt and corrupt[0]["file"].endswith("176/images/000001_depth.png") and corrupt[0]["message"]
    assert all(x["file"] and x["frame_id"] for x in objs)
    for reason, ex in s["skipped_examples"].items():
        assert 1 <= len(ex) <= 3 and all(x["reason"] == reason for x in ex)
    assert "176/images/000001_depth.png" in r.stdout and "unknown_class" in r.stdout


def test_a_shard_leaves_another_shards_changed_unit_to_that_shard(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    (root / "shared.txt").write_text("1")
    for i in range(4):
        (root / f"u{i}.txt").write_text(str(i))
    st = FileStage(str(root))
    assert prepare(st, tmp_path / "c", progress=False).complete
    (root / "u1.txt").write_text("5")  # u1 belongs to shard 1/2
    st.calls.clear()
    r0 = prepare(st, tmp_path / "c", shard="0/2", progress=False)
    assert st.calls == [] and not r0.complete and r0.units_missing == 1 and "u1" in r0.stale
    assert (r0.path / "units" / "u1").is_dir()  # not deleted by shard 0
    r1 = prepare(st, tmp_path / "c", shard="1/2", progress=False)
    assert st.calls == ["u1"] and r1.complete and r1.units_stale == 1
