"""Packaging glue that pyproject.toml cannot say: the top-level ``conf/`` folder ships inside the package as
``thor2exp.conf`` (package data), so an installed wheel finds the app configs through Hydra's search path
``pkg://thor2exp.conf`` (thor2exp.config.config_search_path). Everything else is in pyproject.toml."""

from setuptools import find_namespace_packages, find_packages, setup

CONF_PACKAGES = ["thor2exp.conf",
                 *(f"thor2exp.conf.{p}" for p in find_namespace_packages("conf", exclude=["*__pycache__*"]))]

setup(
    packages=[*find_packages("src"), *CONF_PACKAGES],
    package_dir={"": "src", "thor2exp.conf": "conf"},
    package_data={"thor2exp": ["py.typed"], **{p: ["*.yaml"] for p in CONF_PACKAGES}},
)
