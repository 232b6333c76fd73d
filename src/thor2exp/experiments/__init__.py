"""The experiment layer: the composed apps over the stage apps and the tables across runs (docs/experiments.md).

* :mod:`.pipeline`: ``thor2-run``, the whole THOR2 pipeline (colour network -> render -> descriptor caches ->
  library -> [ViT] -> evaluation -> ``run_summary.json``), each stage skipped when its content-keyed result exists;
* :mod:`.main`: ``thor2-main``, the data half of it (colour network, renders, descriptor caches);
* :mod:`.aggregate`: ``thor2-aggregate``, a sweep's ``run_summary.json`` files -> mean ± std tables;
* :mod:`.fusion_study`: ``thor2-fusion-study``, every fusion rule on the same libraries -> one table.

Nothing below this floor imports it (``tests/test_layout.py``); the console scripts reach it through
:mod:`thor2exp.cli`.
"""
