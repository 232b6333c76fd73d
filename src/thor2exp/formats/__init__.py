"""On-disk formats: one module per format, the single home of its layout (folder and file names, tables, versions).

Each format's writer and its reader import the same module, so the two cannot drift apart:

* :mod:`thor2exp.formats.uwis`: the UW-IS Occluded layout and its video-id table of conditions (spec §6.1, §7),
  written by :mod:`thor2exp.render.scenes` (generated scenes), read by :mod:`thor2exp.data.uwis`;
* :mod:`thor2exp.formats.views`: the synthetic view library, written by :mod:`thor2exp.render.library`, read by
  :mod:`thor2exp.data.synthetic`.

These modules hold constants and pure path / table functions only; they import nothing of this package but
:mod:`thor2exp.errors`, so that ``render`` (writers) and ``data`` (readers) stay independent of each other.
The formats themselves are described in docs/FORMATS.md.
"""
