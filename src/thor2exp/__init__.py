"""thor2exp: reproducible THOR2-style object recognition in cluttered RGB-D scenes.

The package folders follow the pipeline (docs/ARCHITECTURE.md):
color -> geometry -> descriptors -> (render) -> data -> models -> eval.
"""

__version__ = "0.1.0"
