"""``python -m thor2exp.models ...`` = ``thor2-train ...`` (a module entry point: Lightning's DDP launcher re-runs
it in every worker process)."""

from thor2exp.cli import train

if __name__ == "__main__":
    train()
