"""Config values -> frozen parameter dataclasses, strictly (a misspelt key fails and names itself).

Config keys equal constructor argument names (docs/ARCHITECTURE.md), so one generic builder serves every
stage: ``build_params(ColorNetworkParams, cfg.colornet, "colornet")``.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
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


# ---- where the configs are --------------------------------------------------------------------------------------

#: The checkout's top-level config folder (present in a source checkout only).
CHECKOUT_CONF = Path(__file__).resolve().parents[2] / "conf"
#: The same files in an installed package (``setup.py`` maps ``conf/`` to the package ``thor2exp.conf``).
PACKAGE_CONF = "pkg://thor2exp.conf"


def config_search_path() -> str:
    """Where Hydra looks for the app configs: the checkout's ``conf/`` if this module runs from a source
    checkout (editable install or ``PYTHONPATH=src``), else the installed package (``pkg://thor2exp.conf``)."""
    return str(CHECKOUT_CONF) if (CHECKOUT_CONF / "main.yaml").is_file() else PACKAGE_CONF


def config_dir() -> Path:
    """The config folder on disk, checkout or installed package (config values ``pkg://thor2exp.conf/<file>``
    name files in it)."""
    if (CHECKOUT_CONF / "main.yaml").is_file():
        return CHECKOUT_CONF
    from importlib import resources

    return Path(str(resources.files("thor2exp.conf")))


# ---- rules shared by every app's config ------------------------------------------------------------------------


def check_workers(value: Any, where: str) -> int:
    """The one rule for ``workers`` (processes or threads of a stage): an integer >= 1, or -1 = one per CPU core.
    Returns the number to use (-1 becomes ``os.cpu_count()``)."""
    import os

    if isinstance(value, bool) or not isinstance(value, int) or not (value >= 1 or value == -1):
        raise ConfigError(f"{where}={value!r}: must be an integer >= 1, or -1 for one per CPU core")
    return (os.cpu_count() or 1) if value == -1 else value


def check_bool(value: Any, where: str) -> bool:
    """A true / false switch; anything else (``"yes"``, 1) fails naming the key."""
    if not isinstance(value, bool):
        raise ConfigError(f"{where}={value!r}: must be true or false")
    return value


def user_path(value: Any, where: str, required: bool = True) -> str | None:
    """The one rule for every path a user types: ``~`` is expanded and a relative path is relative to the folder
    the command was started from (the working folder; the apps never change it). Returns an absolute path, or
    ``None`` for an unset optional path. The one exception is spelt out: ``pkg://thor2exp.conf/<file>`` names a
    file shipped with the configs (:func:`config_dir`)."""
    import os

    if value is None or value == "":
        if required:
            raise ConfigError(f"{where}: required; set it to a folder, e.g. {where.split('.')[-1]}=outputs/x")
        return None
    if value == "???":
        raise ConfigError(f"{where}: no value set (???); give it on the command line, e.g. "
                          f"{where.split('.', 1)[-1]}=/path")
    if not isinstance(value, (str, os.PathLike)):
        raise ConfigError(f"{where}={value!r}: expected a path")
    value = os.fspath(value)
    if value.startswith(PACKAGE_CONF + "/"):  # a file shipped with the configs (e.g. a preset's mesh manifest)
        return str(config_dir() / value[len(PACKAGE_CONF) + 1:])
    return os.path.abspath(os.path.expanduser(value))


def check_folder_target(path: str, where: str) -> None:
    """A folder the app will write: it may be missing (it is created) but must not be a file, nor lie below one.
    Checked before any work, so a typo fails in a second rather than after a long computation."""
    from pathlib import Path

    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                what = "is a file" if q == p else f"lies below the file {q}"
                raise ConfigError(f"{where}={path}: {what}, not a folder; choose a folder (it is created if missing)")
            return

