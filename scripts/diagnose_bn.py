"""Has every model of a trained library converged? Its accuracy in eval mode, with batch statistics and with
recalibrated BatchNorm statistics, and the first BatchNorm's running / actual variance ratio
(thor2exp.models.convergence; docs/experiments.md, "What THOR's schedule does to convergence").

    python scripts/diagnose_bn.py RUN_DIR [FAMILY [VIEW_SET]]     # RUN_DIR: a finished thor2-run job folder
    python scripts/diagnose_bn.py RUN_DIR --recompute             # measure again instead of reading model.json

(with the THOR2EXP_OUTPUTS of that run: its config's paths are resolved again). Nothing is written. By default the
figures thor2-train recorded in each model.json are printed; a model trained before they were recorded (or
``--recompute``) is measured again on its training / validation split with the same code.
"""

from __future__ import annotations

import sys


def main(argv: list[str]) -> int:
    import json
    from pathlib import Path

    import yaml
    from omegaconf import OmegaConf

    from thor2exp.models.library import ModelLibrary

    recompute = "--recompute" in argv
    argv = [a for a in argv if a != "--recompute"]
    run = Path(argv[0])
    cfg = OmegaConf.to_container(OmegaConf.create(yaml.safe_load((run / ".hydra" / "config.yaml").read_text())),
                                 resolve=True)
    summary = json.loads((run / "run_summary.json").read_text())
    families = [argv[1]] if len(argv) > 1 else ["m1", "m2"]
    view_sets = [argv[2]] if len(argv) > 2 else ["front", "side", "top"]
    library = ModelLibrary.load(summary["library"]["dir"])
    print("model | steps | val acc eval / batch / recalibrated BN | train acc eval / recalibrated | BN1 running/actual "
          "var | verdict")
    for fam in families:
        for vs in view_sets:
            keys = sorted(k for k in library if k[0] == fam and k[1] == vs)
            data = None
            for key in keys:
                lm = library[key]
                conv = lm.info.get("convergence")
                if conv is None or recompute:
                    data = data or _data(fam, vs, cfg)
                    conv = _measure(lm.model, data, key[2], int(lm.info.get("batch_size", 32)))
                a = conv["accuracy"]
                print(f"{fam}/{vs}/L{key[2]} | {lm.info.get('steps', '?')} | {_p(a['val']['eval'])} / "
                      f"{_p(a['val']['batch'])} / {_p(a['val']['recalibrated'])} | {_p(a['train']['eval'])} / "
                      f"{_p(a['train']['recalibrated'])} | {conv['bn_ratio']:.3g} | "
                      + ("NOT CONVERGED: " + "; ".join(conv["reasons"]) if conv["not_converged"] else "converged"))
    return 0


def _p(x) -> str:
    return "  n/a" if x is None else f"{100 * x:5.1f}"


def _data(fam, vs, cfg):
    from pathlib import Path

    from thor2exp.models.data import library_data

    return library_data(fam, vs, str(Path(cfg["data_root"]) / "views"), cfg["cache_dir"],
                        descriptor=cfg["descriptor"], colornet=cfg["colornet"], split=cfg["split"], prepare=False,
                        count=False)


def _measure(model, data, layers: int, batch_size: int):
    import torch

    from thor2exp.models.convergence import convergence_report

    d = int(layers) * data.per_layer_dim
    dm = data.datamodule

    def rows(ds):
        def get(pos):
            x, y = ds.__getitems__(pos)
            return x[:, :d].contiguous(), y
        return get

    with torch.no_grad():
        report, _ = convergence_report(model, (rows(dm.train_set), len(dm.train_set)),
                                       (rows(dm.val_set), len(dm.val_set)), batch_size=batch_size)
    return report


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
