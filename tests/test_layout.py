"""The code layout rules of docs/ARCHITECTURE.md, checked on the source: every module on a floor and every import
going down or sideways, no circle of imports, no private names across modules, one home per on-disk format, test
helpers in ``thor2exp.testing`` only, and no silently skipped tests."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Iterable

import pytest

from thor2exp.camera import Intrinsics

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "thor2exp"
MODULES = sorted(SRC.rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(path: Path, node: ast.ImportFrom) -> str:
    """The absolute module an ``ImportFrom`` reads from (relative imports resolved against ``path``)."""
    if node.level == 0:
        return node.module or ""
    package = _module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    base = package[:len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(absolute module, imported names, line) of every import of ``path``, wherever it sits (lazy ones too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((_absolute(path, node), [a.name for a in node.names], node.lineno))
    return out


#: The floors of docs/ARCHITECTURE.md ("The house"), bottom first: (name, rooms). A room is a package or a module;
#: a module is on the floor of the longest room that is it or a package above it (the root package ``thor2exp``
#: only by that exact name, so a new root module is on no floor until it is placed), and a ``__main__`` module (run
#: by ``python -m``, never imported) is with the entry points. An import goes down or sideways, never up.
FLOORS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundation", ("thor2exp", "thor2exp.errors", "thor2exp.hashing", "thor2exp.config", "thor2exp.runinfo",
                    "thor2exp.interrupt", "thor2exp.camera")),
    ("building blocks", ("thor2exp.formats", "thor2exp.color", "thor2exp.geometry", "thor2exp.descriptors",
                         "thor2exp.cache")),
    ("frame API", ("thor2exp.describe",)),
    ("data and renders", ("thor2exp.data", "thor2exp.render", "thor2exp.describer")),
    ("models", ("thor2exp.models",)),
    ("evaluation", ("thor2exp.eval",)),
    ("experiments and robot", ("thor2exp.experiments", "thor2exp.robot", "thor2exp.recognize")),
    ("entry points", ("thor2exp.cli", "thor2exp.testing")),
)
LIBRARY = {_module_name(p) for p in MODULES}


def _floor(module: str) -> int | None:
    """The index in FLOORS of ``module``'s floor (None: on no floor)."""
    if module.rsplit(".", 1)[-1] == "__main__":
        return len(FLOORS) - 1
    best: tuple[int, int] | None = None
    for i, (_, rooms) in enumerate(FLOORS):
        for room in rooms:
            if module == room or (room != "thor2exp" and module.startswith(room + ".")):
                if best is None or len(room) > best[1]:
                    best = (i, len(room))
    return None if best is None else best[0]


def _resolve(mod: str, names: list[str]) -> list[str]:
    """The library modules an import of ``names`` from ``mod`` runs: ``from pkg import sub`` is the module
    ``pkg.sub`` where that is one, any other name comes from ``mod`` itself (or its nearest package in the library)."""
    subs = [f"{mod}.{n}" for n in names if f"{mod}.{n}" in LIBRARY]
    if len(subs) < len(names) or not names:
        subs.append(mod)
    out = []
    for t in subs:
        while t not in LIBRARY and "." in t:
            t = t.rsplit(".", 1)[0]
        out.append(t)
    return out


def _import_graph() -> dict[str, dict[str, str]]:
    """module -> {imported library module: "file:line" of the first such import}, lazy imports included."""
    graph: dict[str, dict[str, str]] = {}
    for p in MODULES:
        me = _module_name(p)
        edges = graph.setdefault(me, {})
        for mod, names, line in _imports(p):
            if mod.split(".")[0] != "thor2exp":
                continue
            for t in _resolve(mod, names):
                if t != me:
                    edges.setdefault(t, f"{p.relative_to(REPO)}:{line}")
    return graph


def _cycles(graph: dict[str, Iterable[str]]) -> list[list[str]]:
    """The circles of ``graph``: its strongly connected components of two or more nodes, each sorted (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def test_the_import_walker_sees_relative_lazy_and_private_imports(tmp_path):
    """The checks below rely on _imports; a failure here means they would pass vacuously."""
    p = SRC / "geometry" / "cloud.py"
    mods = {m for m, _, _ in _imports(p)}
    assert {"thor2exp.camera", "thor2exp.geometry.checks", "numpy"} <= mods
    fake = SRC / "render" / "fake.py"  # only its location matters for resolving relative imports
    node = ast.parse("from ..data.uwis import _x").body[0]
    assert _absolute(fake, node) == "thor2exp.data.uwis"
    # the floor and circle rules see modules, not names: ``from pkg import sub`` is the module pkg.sub
    assert _resolve("thor2exp", ["cache"]) == ["thor2exp.cache"]
    assert _resolve("thor2exp.cache", ["KeyInputs"]) == ["thor2exp.cache"]
    assert _resolve("thor2exp.cache", ["core", "KeyInputs"]) == ["thor2exp.cache.core", "thor2exp.cache"]
    assert _resolve("thor2exp.data.frames", []) == ["thor2exp.data.frames"]
    assert _resolve("thor2exp.geometry.crops.make_crop", []) == ["thor2exp.geometry.crops"]
    graph = _import_graph()
    assert "thor2exp.geometry.crops" in graph["thor2exp.data.crops"]  # a top-level import
    assert "thor2exp.data.crop_datamodules" in graph["thor2exp.models.vit_app"]  # a lazy one, inside a function
    assert "thor2exp.cache.core" in graph["thor2exp.cache.run"] and "thor2exp.cache" not in graph["thor2exp.cache.run"]


def test_the_floor_and_circle_rules_can_fail():
    assert _floor("thor2exp") == 0 and _floor("thor2exp.errors") == 0
    assert FLOORS[_floor("thor2exp.models.vit_app")][0] == "models"
    assert FLOORS[_floor("thor2exp.describer")][0] == FLOORS[_floor("thor2exp.data.frames")][0]
    assert _floor("thor2exp.models.__main__") == len(FLOORS) - 1
    assert _floor("thor2exp.newcomer") is None and _floor("thor2exp.modelsx") is None
    assert _cycles({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"], "e": []}) == [["a", "b", "c"]]
    assert _cycles({"a": ["b"], "b": [], "c": ["a", "b"]}) == []


def test_the_library_never_imports_tests_benchmarks_or_the_testing_package():
    bad = []
    for p in MODULES:
        inside_testing = _module_name(p).startswith("thor2exp.testing")
        for mod, _, line in _imports(p):
            top = mod.split(".")[0]
            if top in ("tests", "benchmarks", "scripts", "conftest", "fabricate") or \
                    (mod.startswith("thor2exp.testing") and not inside_testing):
                bad.append(f"{p.relative_to(REPO)}:{line} imports {mod}")
    assert not bad, bad


def test_test_helpers_live_in_thor2exp_testing_only():
    stray = [str(p.relative_to(REPO)) for p in MODULES if p.name == "testing.py" or
             (p.stem.startswith("test") and "testing" not in p.parts)]
    assert not stray, f"test helpers outside thor2exp/testing/: {stray}"
    assert (SRC / "testing" / "__init__.py").is_file()


def test_no_private_names_cross_module_boundaries():
    """No ``from m import _x``, no import of a ``_module``, no ``Imported._x`` attribute use in the library."""
    bad = []
    for p in MODULES:
        tree = ast.parse(p.read_text())
        imported: set[str] = set()
        for mod, names, line in _imports(p):
            if not mod.startswith("thor2exp"):
                continue
            if any(_private(part) for part in mod.split(".")):
                bad.append(f"{p.relative_to(REPO)}:{line} imports the private module {mod}")
            for n in names:
                if _private(n):
                    bad.append(f"{p.relative_to(REPO)}:{line} imports the private name {mod}.{n}")
                imported.add(n)
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and \
                    node.value.id in imported and _private(node.attr):
                bad.append(f"{p.relative_to(REPO)}:{node.lineno} uses {node.value.id}.{node.attr}")
    assert not bad, bad


def test_render_and_data_are_independent_and_formats_depend_on_nothing():
    """Writers (render) and readers (data) meet only in thor2exp.formats, which needs nothing but errors."""
    for p in MODULES:
        name = _module_name(p)
        for mod, _, line in _imports(p):
            where = f"{p.relative_to(REPO)}:{line} imports {mod}"
            if name.startswith("thor2exp.render"):
                assert not mod.startswith("thor2exp.data"), where
            if name.startswith("thor2exp.data"):
                assert not mod.startswith("thor2exp.render"), where
            if name.startswith("thor2exp.formats") and mod.startswith("thor2exp"):
                assert mod.startswith(("thor2exp.formats", "thor2exp.errors")), where


def test_every_module_is_on_a_floor_and_imports_only_down_or_sideways():
    """docs/ARCHITECTURE.md's floors: foundation at the bottom, the experiments and the robot at the top, and no
    import (lazy ones included) from a lower floor to a higher one."""
    unplaced = sorted(m for m in LIBRARY if _floor(m) is None)
    assert not unplaced, f"modules on no floor: add them to FLOORS here and to docs/ARCHITECTURE.md: {unplaced}"
    text = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    assert [name for name, _ in FLOORS if f"| {name} |" not in text] == [], "a floor missing from the doc's table"
    up = []
    for module, edges in sorted(_import_graph().items()):
        mine = _floor(module)
        for target, where in sorted(edges.items()):
            theirs = _floor(target)
            if theirs is not None and theirs > mine:
                up.append(f"{where} imports {target} (floor {theirs} {FLOORS[theirs][0]}) from floor {mine} "
                          f"{FLOORS[mine][0]}")
    assert not up, "imports reaching up a floor:\n" + "\n".join(up)


def _room(module: str) -> str:
    """The FLOORS room that places ``module``."""
    return max((r for _, rooms in FLOORS for r in rooms
                if module == r or (r != "thor2exp" and module.startswith(r + "."))), key=len)


def test_the_building_blocks_import_none_of_each_other():
    """formats, color, geometry, descriptors and cache need only the foundation (they meet in the floors above)."""
    (blocks,) = [i for i, (name, _) in enumerate(FLOORS) if name == "building blocks"]
    bad = [f"{where} imports {target}" for module, edges in sorted(_import_graph().items()) if _floor(module) == blocks
           for target, where in sorted(edges.items()) if _floor(target) == blocks and _room(target) != _room(module)]
    assert not bad, bad


def test_no_circle_of_imports():
    """No two modules import each other, directly or around a loop, lazily or not (a package's ``__init__`` counts
    as the module ``pkg``; ``from pkg import sub`` as the module ``pkg.sub``)."""
    graph = _import_graph()
    circles = _cycles(graph)
    lines = [f"circle {' <-> '.join(c)}: " + "; ".join(f"{graph[a][b]} imports {b}" for a in c for b in c
                                                       if b in graph[a]) for c in circles]
    assert not circles, "\n".join(lines)


def _definitions(kind: type, name: str) -> list[str]:
    out = []
    for p in MODULES:
        for node in ast.walk(ast.parse(p.read_text())):
            if kind is ast.FunctionDef and isinstance(node, ast.FunctionDef) and node.name == name:
                out.append(str(p.relative_to(SRC)))
            if kind is ast.Assign and isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                    out.append(str(p.relative_to(SRC)))
    return out


@pytest.mark.parametrize("kind, name, home", [
    (ast.FunctionDef, "view_paths", "formats/views.py"),
    (ast.FunctionDef, "view_files", "formats/views.py"),
    (ast.FunctionDef, "decode_video", "formats/uwis.py"),
    (ast.FunctionDef, "uwis_video_id", "formats/uwis.py"),
    (ast.Assign, "UWIS_VIDEO_CELLS", "formats/uwis.py"),
    (ast.Assign, "UWIS_CLASSES", "formats/uwis.py"),
    (ast.Assign, "OCCLUSION_NAMES", "formats/uwis.py"),
    (ast.Assign, "FRAME_SUFFIXES", "formats/uwis.py"),
    (ast.FunctionDef, "scaled", "camera.py"),
])
def test_one_home_per_format_table_and_helper(kind, name, home):
    assert _definitions(kind, name) == [home]


def test_the_image_scaling_formula_exists_once():
    """The pixel-centre mapping of the principal point, (c + 0.5) * s - 0.5, is written in one place."""
    formula = re.compile(r"\bc[xy] \+ 0\.5\) \* \w+ - 0\.5")
    hits = [str(p.relative_to(SRC)) for p in MODULES for _ in formula.finditer(p.read_text())]
    assert hits == ["camera.py", "camera.py"]  # cx and cy


def test_intrinsics_scaled_keeps_pixel_centres():
    from thor2exp.render.scenes import scene_intrinsics

    K = Intrinsics.uwis()
    assert K.scaled(1.0) is K
    k4 = K.scaled(0.25)
    assert (k4.width, k4.height) == (320, 180)
    assert k4.fx == K.fx * 0.25 and k4.cy == (K.cy + 0.5) * 0.25 - 0.5
    centred = Intrinsics(100, 100, 63.5, 35.5, 128, 72).scaled(0.5)  # principal point at the image centre ...
    assert (centred.cx, centred.cy) == (31.5, 17.5) and (centred.width, centred.height) == (64, 36)  # ... stays
    assert scene_intrinsics(0.25) == k4 and scene_intrinsics(1.0) == K
    tiny = Intrinsics(10, 10, 1.5, 1.5, 4, 4).scaled(0.01)
    assert (tiny.width, tiny.height) == (1, 1)  # never a zero-size image


def test_no_test_skips_on_an_installed_dependency():
    """Every import of the tests is a declared dependency: an import failure must fail, not skip."""
    bad = []
    for p in sorted((REPO / "tests").glob("*.py")):
        if p.name == Path(__file__).name:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "importorskip":
                bad.append(f"{p.name}:{node.lineno}")
    assert not bad, bad


_NEEDS_MESHES = """
def test_uses_meshes(shared_meshes):
    assert shared_meshes.is_dir()
"""


def _run_pytest(tmp_path: Path, **env: str) -> subprocess.CompletedProcess:
    (tmp_path / "conftest.py").write_text((REPO / "tests" / "conftest.py").read_text())
    (tmp_path / "test_needs_meshes.py").write_text(_NEEDS_MESHES)
    clean = {k: v for k, v in os.environ.items() if k not in ("CI", "THOR2EXP_REQUIRE_SHARED", "THOR2EXP_SHARED")}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", str(tmp_path)],
                          cwd=tmp_path, env={**clean, **env}, capture_output=True, text=True, timeout=120)


@pytest.mark.slow  # ~18 s (four pytest subprocesses); .ci/run's THOR2EXP_REQUIRE_SHARED is checked below
def test_shared_meshes_skip_locally_but_fail_where_required(tmp_path):
    missing = str(tmp_path / "no_shared_here")
    r = _run_pytest(tmp_path, THOR2EXP_SHARED=missing)
    assert r.returncode == 0 and "1 skipped" in r.stdout and "THOR2EXP_SHARED" in r.stdout, r.stdout
    for env in ({"THOR2EXP_REQUIRE_SHARED": "1"}, {"CI": "true"}):
        r = _run_pytest(tmp_path, THOR2EXP_SHARED=missing, **env)
        assert r.returncode != 0 and "shared meshes not found" in r.stdout, r.stdout
    meshes = tmp_path / "elsewhere" / "assets" / "meshes" / "cube"
    meshes.mkdir(parents=True)
    (meshes / "textured.obj").write_text("v 0 0 0\n")
    r = _run_pytest(tmp_path, THOR2EXP_SHARED=str(tmp_path / "elsewhere"), THOR2EXP_REQUIRE_SHARED="1")
    assert r.returncode == 0 and "1 passed" in r.stdout, r.stdout


def test_ci_requires_the_shared_meshes():
    text = (REPO / ".ci" / "run").read_text()
    lines = [ln.strip() for ln in text.splitlines() if not ln.strip().startswith("#")]
    assert "export THOR2EXP_REQUIRE_SHARED=1" in lines
    assert lines.index("export THOR2EXP_REQUIRE_SHARED=1") < next(i for i, ln in enumerate(lines) if "test.sh" in ln)


def test_ci_runs_the_slow_tests_and_the_default_suite_does_not(tmp_path):
    """.ci/run calls the README's command with --all; scripts/test.sh maps --all (or THOR2EXP_TESTS=all) to both the
    default and the slow tests and runs only the default ones otherwise (run here on a stand-in checkout)."""
    lines = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines() if not ln.strip().startswith("#")]
    assert "bash scripts/test.sh --all" in lines
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "test.sh").write_text((REPO / "scripts" / "test.sh").read_text())
    (tmp_path / "scripts" / "setup.sh").write_text("echo '[setup] stand-in'\n")
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    py = tmp_path / ".venv" / "bin" / "python"
    py.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    py.chmod(0o755)
    (tmp_path / "pytest.ini").write_text("[pytest]\naddopts = -m 'not slow' -p no:cacheprovider\n"
                                         "markers =\n    slow: slow\n")
    (tmp_path / "test_two.py").write_text("import pytest\n\ndef test_fast():\n    pass\n\n"
                                          "@pytest.mark.slow\ndef test_slow():\n    pass\n")
    env = {k: v for k, v in os.environ.items() if k != "THOR2EXP_TESTS"}

    def run(*args: str, **extra: str) -> str:
        r = subprocess.run(["bash", str(tmp_path / "scripts" / "test.sh"), *args], env={**env, **extra},
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        return r.stdout

    assert "1 passed, 1 deselected" in run()
    everything = run("--all")
    assert "2 passed" in everything and "deselected" not in everything
    assert "2 passed" in run(THOR2EXP_TESTS="all")
