"""Why is M1 weak in the demo? Accuracy of a trained library's models with their BatchNorm running statistics as
trained, and after re-estimating them over the training set (docs/experiments.md, "Why M1 is weak").

    python scripts/diagnose_bn.py RUN_DIR [FAMILY [VIEW_SET]]     # RUN_DIR: a finished thor2-run job folder

(with the THOR2EXP_OUTPUTS of that run: its config's paths are resolved again).

Nothing is written: the models are loaded, evaluated in eval mode on their training and validation split, then each
BatchNorm's running mean / variance is replaced by the plain average over the whole training split (eval-mode
dropout, ``momentum=None``) and the model is evaluated again. It also prints, for the first BatchNorm, the ratio of
the running variance to the variance of the training split's pre-activations (1 = converged).
"""

from __future__ import annotations

import sys

import torch


def main(argv: list[str]) -> int:
    import json
    from pathlib import Path

    import yaml
    from omegaconf import OmegaConf

    from thor2exp.models.library import ModelLibrary

    run = Path(argv[0])
    cfg = OmegaConf.to_container(OmegaConf.create(yaml.safe_load((run / ".hydra" / "config.yaml").read_text())),
                                 resolve=True)
    summary = json.loads((run / "run_summary.json").read_text())
    families = [argv[1]] if len(argv) > 1 else ["m1", "m2"]
    view_sets = [argv[2]] if len(argv) > 2 else ["front", "side", "top"]
    library = ModelLibrary.load(summary["library"]["dir"])
    print("family view_set L | acc train/val as trained | acc train/val re-estimated BN | running var / var (BN 1)")
    for fam in families:
        for vs in view_sets:
            data = _data(fam, vs, cfg)
            xt, yt = data.datamodule.train_set.__getitems__(list(range(len(data.datamodule.train_set))))
            xv, yv = data.datamodule.val_set.__getitems__(list(range(len(data.datamodule.val_set))))
            for key in sorted(k for k in library if k[0] == fam and k[1] == vs):
                m = library[key].model
                d = key[2] * data.per_layer_dim
                m.eval()
                acc = lambda x, y: _accuracy(m, x[:, :d], y)
                before = (acc(xt, yt), acc(xv, yv))
                with torch.no_grad():
                    pre = m.linears[0](xt[:, :d])
                ratio = float((m.norms[0].running_var / pre.var(0, unbiased=False).clamp_min(1e-30)).median())
                _reestimate(m, xt[:, :d])
                after = (acc(xt, yt), acc(xv, yv))
                print(f"{fam} {vs:<5} L{key[2]} | {100 * before[0]:5.1f} / {100 * before[1]:5.1f} | "
                      f"{100 * after[0]:5.1f} / {100 * after[1]:5.1f} | {ratio:.3g}")
    return 0


def _data(fam, vs, cfg):
    from pathlib import Path

    from thor2exp.models.data import library_data

    return library_data(fam, vs, str(Path(cfg["data_root"]) / "views"), cfg["cache_dir"],
                        descriptor=cfg["descriptor"], colornet=cfg["colornet"], split=cfg["split"], prepare=False,
                        count=False)


def _accuracy(model, x, y) -> float:
    with torch.no_grad():
        return float((model(x).argmax(1) == y).float().mean())


def _reestimate(model, x):
    """Running statistics = the average over ``x`` (BN in train mode with momentum None, dropout off)."""
    norms = [*model.norms] + ([model.out_norm] if model.out_norm is not None else [])
    saved = [bn.momentum for bn in norms]
    for bn in norms:
        bn.reset_running_stats()
        bn.momentum = None
        bn.train()
    with torch.no_grad():
        for i in range(0, len(x), 64):
            model(x[i:i + 64])
    for bn, mom in zip(norms, saved):
        bn.momentum = mom
    model.eval()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
