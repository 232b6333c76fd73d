"""thor2exp: reproducible THOR2-style object recognition in cluttered RGB-D scenes.

The package folders follow the pipeline (docs/ARCHITECTURE.md):
color -> geometry -> descriptors -> (render) -> data -> models -> eval; ``formats`` holds the on-disk layouts that
``render`` writes and ``data`` reads, ``testing`` the stand-ins for tests and benchmarks.
"""

__version__ = "0.1.0"
