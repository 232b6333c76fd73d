"""thor2exp: reproducible THOR2-style object recognition in cluttered RGB-D scenes.

The package is a house of floors (docs/ARCHITECTURE.md; imports only go down): the foundation at the root
(errors, hashing, config, runinfo, interrupt, camera), the building blocks (formats, color, geometry, descriptors,
cache), the frame API (describe), data and renders (data, render, describer), models, eval, then experiments and
robot, and the entry points (cli, testing). ``formats`` holds the on-disk layouts that ``render`` writes and
``data`` reads, ``testing`` the stand-ins for tests and benchmarks.
"""

__version__ = "0.1.0"
