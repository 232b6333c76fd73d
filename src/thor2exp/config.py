"""Config values -> frozen parameter dataclasses, strictly (a misspelt key fails and names itself).

Config keys equal constructor argument names (docs/ARCHITECTURE.md), so one generic builder serves every
stage: ``build_params(ColorNetworkParams, cfg.colornet, "colornet")``.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Mapping, TypeVar

from .errors import ConfigError

T = TypeVar("T")


def to_plain(value: Any) -> Any:
    """An OmegaConf container -> plain (resolved) dicts and lists; anything else is returned as it is."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, (DictConfig, ListConfig)):
            return OmegaConf.to_container(value, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return value


def _coerce(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
        return build_params(tp, value, where)
    if origin is tuple and isinstance(value, (list, tuple)):
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))) if args else tuple(value)
    if origin is typing.Union or (origin is not None and str(origin) == "types.UnionType"):
        for a in typing.get_args(tp):
            if a is type(None) and value is None:
                return None
        for a in typing.get_args(tp):
            if a is not type(None):
                try:
                    return _coerce(a, value, where)
                except ConfigError:
                    continue
        return value
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is tuple and isinstance(value, list):
        return tuple(value)
    return value


def build_params(cls: type[T], mapping: Mapping[str, Any] | Any | None, where: str | None = None) -> T:
    """Build the (possibly nested) frozen dataclass ``cls`` from ``mapping``.

    Missing keys take the dataclass defaults (the paper / reference values); unknown keys raise
    :class:`ConfigError` listing the allowed keys; nested dataclass fields accept nested mappings; lists
    become tuples where the field is a tuple.
    """
    where = where or cls.__name__
    mapping = to_plain(mapping) or {}
    if dataclasses.is_dataclass(mapping) and isinstance(mapping, cls):
        return mapping
    if not isinstance(mapping, Mapping):
        raise ConfigError(f"{where}: expected a mapping of parameters for {cls.__name__}, got {type(mapping).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown} for {cls.__name__}; allowed: {sorted(fields)}. Check the spelling."
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _coerce(hints.get(k, Any), v, f"{where}.{k}") for k, v in mapping.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: invalid parameters for {cls.__name__}: {e}") from e


def params_to_dict(params: Any) -> dict[str, Any]:
    """Frozen dataclass -> plain dict (tuples as lists), the inverse of :func:`build_params`."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(params)
