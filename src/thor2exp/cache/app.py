"""The ``thor2-cache`` app: ``list`` the entries of a cache folder, ``gc`` the unreferenced ones.

::

    thor2-cache list                              # <outputs>/cache, references from run records under <outputs>
    thor2-cache list --cache-dir /scratch/cache --runs outputs --runs /scratch/runs --json
    thor2-cache gc                                # dry run: what would be deleted, and why the rest is kept
    thor2-cache gc --yes                          # delete (also accepted: dry_run=false)

``<outputs>`` is ``$THOR2EXP_OUTPUTS`` (default ``outputs``), as in the other apps; relative paths are relative
to the folder the command was started from. "Referenced" is defined in :mod:`thor2exp.cache.manage`.
Exit status: 0, or 2 for a bad argument (one line on stderr).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from .manage import format_age, format_bytes, gc, list_entries

__all__ = ["main"]


def _outputs() -> Path:
    return Path(os.environ.get("THOR2EXP_OUTPUTS") or "outputs")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="thor2-cache", description="List or garbage-collect descriptor cache entries.")
    p.add_argument("command", choices=("list", "gc"))
    p.add_argument("--cache-dir", default=None, help="cache folder (default $THOR2EXP_OUTPUTS/cache, else outputs/cache)")
    p.add_argument("--runs", action="append", default=None,
                   help="folder searched for run records (run_info.json, *_summary.json); repeatable "
                        "(default $THOR2EXP_OUTPUTS, else outputs)")
    p.add_argument("--keep", action="append", default=[], help="stage/key or key to keep regardless (repeatable)")
    p.add_argument("--stage", default=None, help="list: only this stage")
    p.add_argument("--min-age-hours", type=float, default=1.0,
                   help="gc: never delete entries modified less than this many hours ago (default 1)")
    p.add_argument("--yes", action="store_true", help="gc: really delete (default: dry run)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    return p


_KV = {"cache_dir": "--cache-dir", "runs": "--runs", "keep": "--keep", "stage": "--stage",
       "min_age_hours": "--min-age-hours"}


def _translate(argv: Sequence[str]) -> list[str]:
    """Accept the Hydra-style ``key=value`` spelling of the other apps too (``dry_run=false`` = ``--yes``)."""
    out: list[str] = []
    for a in argv:
        k, eq, v = a.partition("=")
        if eq and not a.startswith("-"):
            if k == "dry_run":
                if v.lower() in ("false", "0", "no"):
                    out.append("--yes")
                elif v.lower() not in ("true", "1", "yes"):
                    raise SystemExit(_fail(f"dry_run={v!r}: expected true or false"))
                continue
            if k in _KV:
                out += [_KV[k], v]
                continue
            raise SystemExit(_fail(f"unknown setting {k!r}; allowed: {sorted(_KV) + ['dry_run']}"))
        out.append(a)
    return out


def _fail(msg: str) -> int:
    print(f"thor2-cache: error: {msg}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("thor2-cache: interrupted; entries deleted so far are gone, every other entry is untouched "
              "(rerun to continue)", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    args = _parser().parse_args(_translate(sys.argv[1:] if argv is None else argv))
    cache_dir = Path(args.cache_dir) if args.cache_dir else _outputs() / "cache"
    runs = [Path(r) for r in (args.runs or [_outputs()])]
    if cache_dir.exists() and not cache_dir.is_dir():
        return _fail(f"--cache-dir {cache_dir} is a file, not a cache folder")
    now = time.time()
    if args.command == "list":
        entries = list_entries(cache_dir, stage=args.stage, runs=runs, keep=args.keep)
        if args.json:
            print(json.dumps([e.to_dict(now) for e in entries], indent=1))
            return 0
        print(f"cache {cache_dir}: {len(entries)} entries, {format_bytes(sum(e.bytes for e in entries))}; "
              f"references from run records under {', '.join(map(str, runs))}")
        for e in entries:
            state = "complete" if e.complete else "incomplete"
            ref = f"referenced ({len(e.referenced_by)} record(s))" if e.referenced else "unreferenced"
            n = "" if e.n_records is None else f"  {e.n_records} records"
            print(f"  {e.stage}/{e.key}  {format_bytes(e.bytes):>10}  age {format_age(e.age_s(now)):>6}  "
                  f"{state:<10}  {ref}{'  IN USE' if e.in_use else ''}{n}")
        return 0
    rep = gc(cache_dir, runs, dry_run=not args.yes, min_age_s=args.min_age_hours * 3600.0, keep=args.keep)
    if args.json:
        print(json.dumps(rep.to_dict(), indent=1))
        return 0
    verb = "would delete" if rep.dry_run else "deleted"
    print(f"thor2-cache gc {cache_dir}: {verb} {len(rep.deleted)} entries ({format_bytes(rep.bytes_freed)}), "
          f"kept {len(rep.kept)}")
    for e in rep.deleted:
        print(f"  {verb}  {e.stage}/{e.key}  {format_bytes(e.bytes)}  age {format_age(e.age_s(now))}")
    for e in rep.kept:
        print(f"  kept     {e.stage}/{e.key}  ({rep.reasons[str(e.path)]})")
    if rep.dry_run and rep.deleted:
        print("dry run: nothing was deleted; rerun with --yes (or dry_run=false) to delete")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
