"""Run named benchmarks and print a table (or JSON lines).

Usage::

    python benchmarks/run.py colornet descriptors [--quick] [--json]
    python benchmarks/run.py --list

Each benchmark NAME lives in ``benchmarks/bench_NAME.py`` and defines ``run(quick: bool) -> list[dict]``
(rows made by ``benchmarks.util.result``). Every benchmark runs in its own fresh Python process, so peak
memory figures are per benchmark and one benchmark's caches cannot flatter another's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def available() -> list[str]:
    return sorted(p.stem[len("bench_"):] for p in HERE.glob("bench_*.py"))


def _run_child(name: str, quick: bool) -> list[dict]:
    code = (
        "import json, sys; sys.path.insert(0, %r); "
        "from benchmarks import bench_%s as b; "
        "print('@@RESULT@@' + json.dumps(b.run(quick=%r)))" % (str(ROOT), name, quick)
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout + proc.stderr)
        return [{"metric": "ERROR", "value": float("nan"), "unit": "", "target": f"exit {proc.returncode}",
                 "ok": False}]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("@@RESULT@@")][-1]
    return json.loads(line[len("@@RESULT@@"):])


def _fmt(v: float) -> str:
    if v != v:
        return "nan"
    if abs(v) >= 100:
        return f"{v:.1f}"
    if abs(v) >= 1:
        return f"{v:.3f}"
    return f"{v:.4g}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help="benchmarks to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes / fewer repeats (for smoke tests)")
    ap.add_argument("--json", action="store_true", help="one JSON object per line instead of a table")
    ap.add_argument("--list", action="store_true", help="list the available benchmarks")
    args = ap.parse_args(argv)
    names = args.names or available()
    if args.list:
        print("\n".join(available()))
        return 0
    unknown = [n for n in names if n not in available()]
    if unknown:
        ap.error(f"unknown benchmark(s) {unknown}; available: {available()}")
    rows = []
    for name in names:
        for r in _run_child(name, args.quick):
            rows.append({"benchmark": name, **r})
            if args.json:
                print(json.dumps({"benchmark": name, **r}), flush=True)
    if not args.json:
        headers = ["benchmark", "metric", "value", "unit", "target", "ok"]
        table = [[r["benchmark"], r["metric"], _fmt(r["value"]), r["unit"], r.get("target", ""),
                  {True: "yes", False: "NO", None: ""}[r.get("ok")]] for r in rows]
        widths = [max(len(h), *(len(t[i]) for t in table)) if table else len(h) for i, h in enumerate(headers)]
        print("  ".join(h.ljust(w) for h, w in zip(headers, widths)))
        print("  ".join("-" * w for w in widths))
        for t in table:
            print("  ".join(c.ljust(w) for c, w in zip(t, widths)))
    return 0 if all(r.get("ok", True) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
