"""Deprecated location of the cache engine: it lives in :mod:`thor2exp.cache` (domain-free) now.

Kept so that ``from thor2exp.data.cache import prepare, load, ...`` goes on working; new code imports
:mod:`thor2exp.cache`.
"""

from ..cache import *  # noqa: F401,F403
from ..cache import __all__  # noqa: F401
from ..cache.core import read_json as _read_json, write_json as _write_json  # noqa: F401
from ..errors import CacheError, ConfigError, SkipCounter  # noqa: F401  (the old module re-exported them)
