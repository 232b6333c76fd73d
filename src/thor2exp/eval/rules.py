"""Rule codes as data (spec §6.6): which return codes make a predicted class "possible".

* A table (``conf/rules/<name>.yaml``, ``variants: {variant: {class: [codes]}}``): UW-IS holds THOR's table as
  published (``compat``, scissors [14] included) and a ``corrected`` variant (scissors [4]).
* For any other class list the codes are **derived from the objects' dimensions** with the paper's 20 %
  threshold (:func:`derive_codes`): an object with AABB extents d1 ≥ d2 ≥ d3 has the three face areas
  d1·d2, d1·d3, d2·d3. THOR's ``cmp3`` (tolerance 0.2) of these areas in each of the 6 orders in which a
  camera can see them (a1 = the camera-facing face) gives codes; each code stands for its *shape class*:
  0 (all similar) -> [0]; 11 / 21 / 31 (two similar, the third smaller: a can, a screwdriver) -> [11, 21, 31];
  12 / 22 / 32 (two similar, the third greater: a plate, a bowl) -> [12, 22, 32]; 4 (all different) -> [4].
  The class's codes are the union over the 6 orders. For clear-cut shapes that is one shape class; the 20 %
  similarity is not transitive, so a borderline object (areas a ≈ b ≈ c but a ≉ c, e.g. a mug) gets two, as
  THOR's mug [0, 11, 21, 31] and pitcher_base [11, 21, 31, 4] do. THOR's table is hand-made and is not
  reproduced everywhere (tennis_ball is listed as [12, 22, 32], a ball derives [0]).
* Where the dimensions come from (``rules.dimensions``): ``library`` (default) = the extents the model library
  recorded from its meshes in the pose they were rendered in (``classes.json``, from the view library's
  ``extent_m``), so a user's own meshes need no hand-written file; ``procedural``; or a YAML ``class: [x, y, z]``.
* ``mode=none``: no rule matrix (confidence only, the ``no_rule_codes`` ablation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from ..errors import ConfigError
from ..geometry.facts import cmp3
from .decision import RETURN_CODES

__all__ = ["RuleCodes", "SHAPE_CLASSES", "load_table", "derive_codes", "rule_matrix", "mesh_dimensions",
           "procedural_dimensions", "resolve_rules", "describe_rules", "RULE_MODES"]

SHAPE_CLASSES = {0: (0,), 11: (11, 21, 31), 21: (11, 21, 31), 31: (11, 21, 31), 12: (12, 22, 32),
                 22: (12, 22, 32), 32: (12, 22, 32), 4: (4,)}
RULE_MODES = ("auto", "table", "derive", "none")
CONF_RULES = Path(__file__).resolve().parents[3] / "conf" / "rules"


@dataclass(frozen=True)
class RuleCodes:
    """Class name -> the return codes that make that class "possible"; ``source`` says where they came from."""

    codes: Mapping[str, tuple[int, ...]]
    source: str

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "codes": {k: list(v) for k, v in sorted(self.codes.items())}}


def load_table(path: str | Path, variant: str = "compat") -> RuleCodes:
    """Read a rule table (YAML, ``variants: {name: {class: [codes]}}``); a bad file or variant names itself."""
    p = Path(path)
    if not p.is_absolute() and not p.exists() and (CONF_RULES / p.name).exists():
        p = CONF_RULES / p.name
    try:
        doc = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"rules.table={path}: no such file (the UW-IS table is conf/rules/uwis.yaml)") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"rules.table={p}: not valid YAML ({e})") from e
    variants = (doc or {}).get("variants") if isinstance(doc, dict) else None
    if not isinstance(variants, dict) or variant not in variants:
        have = sorted(variants) if isinstance(variants, dict) else []
        raise ConfigError(f"rules.variant={variant!r}: {p} has variants {have}")
    codes: dict[str, tuple[int, ...]] = {}
    for cls, vals in (variants[variant] or {}).items():
        if not isinstance(vals, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            raise ConfigError(f"{p}: variants.{variant}.{cls} must be a list of integer codes, got {vals!r}")
        codes[str(cls)] = tuple(int(v) for v in vals)
    return RuleCodes(codes, f"table:{p.name}#{variant}")


def shape_codes(extent: Sequence[float], tolerance: float = 0.20) -> tuple[int, ...]:
    """The rule codes of one object from its AABB extents (any order, any unit): see the module docstring."""
    from itertools import permutations

    d = sorted((float(v) for v in extent), reverse=True)
    if len(d) != 3 or not all(np.isfinite(d)) or d[2] <= 0:
        raise ConfigError(f"object dimensions {list(extent)}: need three finite extents > 0")
    areas = (d[0] * d[1], d[0] * d[2], d[1] * d[2])
    codes = set()
    for a in permutations(areas):  # the 20 % similarity is not transitive: borderline objects get two classes
        codes.update(SHAPE_CLASSES[cmp3(*a, tolerance)])
    return tuple(c for c in RETURN_CODES if c in codes)


def derive_codes(dimensions: Mapping[str, Sequence[float]], tolerance: float = 0.20,
                 dimensions_source: str | None = None) -> RuleCodes:
    """Rule codes of every class from its dimensions (class -> (3,) extents) with the 20 % threshold;
    ``dimensions_source`` (where the dimensions came from) enters :attr:`RuleCodes.source`."""
    where = "" if dimensions_source is None else f"{dimensions_source}:"
    return RuleCodes({str(k): shape_codes(v, tolerance) for k, v in dimensions.items()},
                     f"derived:{where}tolerance={tolerance}")


def mesh_dimensions(objects: Sequence[Any]) -> dict[str, tuple[float, float, float]]:
    """AABB extents (metres, object frame) of ObjectSpecs' meshes: class name -> (x, y, z)."""
    out = {}
    for o in objects:
        v = np.asarray(o.load().vertices if hasattr(o, "load") else o.mesh.vertices, dtype=np.float64)
        ext = v.max(axis=0) - v.min(axis=0)
        out[str(o.name)] = tuple(float(x) for x in ext)
    return out


def procedural_dimensions(seed: int = 0) -> dict[str, tuple[float, float, float]]:
    """The AABB extents of :func:`thor2exp.render.procedural.procedural_objects` (seed-dependent sizes)."""
    from ..render.procedural import procedural_objects

    return mesh_dimensions(procedural_objects(seed))


def rule_matrix(class_names: Sequence[str], rules: RuleCodes) -> np.ndarray:
    """(n_classes, len(RETURN_CODES)) bool: class i is possible for code column j.

    Every class must have an entry (a class without one raises, naming it and the rule source); a code outside
    :data:`RETURN_CODES` (THOR's scissors [14]) is kept as data but can never match.
    """
    missing = [c for c in class_names if c not in rules.codes]
    if missing:
        raise ConfigError(f"rule codes ({rules.source}) have no entry for class(es) {missing}; add them to the "
                          f"table or use rules.mode=derive with their dimensions")
    col = {c: j for j, c in enumerate(RETURN_CODES)}
    m = np.zeros((len(class_names), len(RETURN_CODES)), dtype=bool)
    for i, c in enumerate(class_names):
        for code in rules.codes[c]:
            if code in col:
                m[i, col[code]] = True
    return m


def _read_dimensions(path: str | Path) -> dict[str, tuple[float, float, float]]:
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"rules.dimensions={path}: no such file (YAML: class -> [x, y, z])") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"rules.dimensions={p}: expected a mapping class -> [x, y, z]")
    return {str(k): tuple(float(x) for x in v) for k, v in doc.items()}


def resolve_rules(cfg: Mapping[str, Any] | None, class_names: Sequence[str],
                  library_dimensions: Mapping[str, Sequence[float]] | None = None,
                  library_source: str = "library") -> tuple[np.ndarray | None, RuleCodes | None]:
    """The rule matrix for ``class_names`` from the ``rules`` config.

    Keys: ``mode`` (auto | table | derive | none), ``table`` (a YAML path or a name under conf/rules/),
    ``variant`` (compat | corrected), ``dimensions`` (``library``: ``library_dimensions``, the extents the model
    library recorded from its meshes, :func:`thor2exp.models.library.read_classes_json`; ``procedural``; or a YAML
    class -> [x, y, z]), ``procedural_seed``, ``tolerance`` (0.2). ``auto``: the table when it covers every class,
    else the derived codes. ``library_source`` names the library's file in :attr:`RuleCodes.source`. Returns
    (matrix or None, the RuleCodes used or None).
    """
    c = {"mode": "auto", "table": "uwis.yaml", "variant": "compat", "dimensions": "library",
         "procedural_seed": 0, "tolerance": 0.2, **dict(cfg or {})}
    unknown = sorted(set(c) - {"mode", "table", "variant", "dimensions", "procedural_seed", "tolerance"})
    if unknown:
        raise ConfigError(f"rules.{unknown[0]}: unknown key; rules keys are mode, table, variant, dimensions, "
                          f"procedural_seed, tolerance")
    mode = c["mode"]
    if mode not in RULE_MODES:
        raise ConfigError(f"rules.mode={mode!r}: choose one of {list(RULE_MODES)}")
    if mode == "none":
        return None, None
    if mode in ("auto", "table"):
        table = load_table(c["table"], str(c["variant"]))
        if mode == "table" or all(n in table.codes for n in class_names):
            return rule_matrix(class_names, table), table
    dims_src = c["dimensions"]
    if dims_src == "library":
        dims = dict(library_dimensions or {})
        lacking = [n for n in class_names if n not in dims]
        if lacking:
            raise ConfigError(
                f"rules.dimensions=library: the model library records no extent for class(es) {lacking} "
                f"({library_source}); a library trained before the extents were recorded gets them when thor2-train "
                f"runs on it again (finished models are kept; its view library must be re-rendered by thor2-render "
                f"first if it predates them too), or give them: rules.dimensions=<YAML class: [x, y, z] in metres> "
                f"(rules.dimensions=procedural for the procedural objects)")
        where = library_source
    elif dims_src == "procedural":
        dims, where = procedural_dimensions(int(c["procedural_seed"])), f"procedural(seed={int(c['procedural_seed'])})"
    else:
        dims, where = _read_dimensions(dims_src), str(dims_src)
    rules = derive_codes({k: dims[k] for k in class_names if k in dims}, float(c["tolerance"]), where)
    return rule_matrix(class_names, rules), rules


def describe_rules(rules: RuleCodes | None, mode: str = "auto", class_names: Sequence[str] | None = None) -> str:
    """One line saying which rule codes an evaluation used and where they came from (printed by thor2-eval), with
    the codes of ``class_names`` (default: every class of ``rules``) in that order."""
    if rules is None:
        return f"rule codes: none (rules.mode={mode}: the more confident view set decides)"
    names = list(rules.codes) if class_names is None else [n for n in class_names if n in rules.codes]
    codes = ", ".join(f"{k} {list(rules.codes[k])}" for k in names)
    if rules.source.startswith("table:"):
        what = f"THOR's table {rules.source[len('table:'):]}"
    else:
        body = rules.source[len("derived:"):]
        src, _, tol = body.rpartition(":")
        what = (f"derived from the class extents in {src or '?'} ({tol.replace('tolerance=', '')} tolerance, "
                f"spec §6.6)")
    return f"rule codes: {what}: {codes}"
