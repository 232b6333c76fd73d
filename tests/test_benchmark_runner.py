"""The benchmark runner: discovery, JSON-lines output, unknown names rejected (uses the quick readers benchmark)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "run.py"), *args], capture_output=True,
                          text=True, cwd=REPO, timeout=300)


def test_list_and_json_lines():
    listed = _run("--list").stdout.split()
    assert {"colornet", "descriptors", "render", "data", "readers"} <= set(listed)
    proc = _run("readers", "--quick", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    assert len(rows) == 3
    for r in rows:
        assert r["benchmark"] == "readers" and {"metric", "value", "unit"} <= set(r)
        assert r["value"] > 0 and r["unit"] == "ms"


def test_unknown_benchmark_is_rejected():
    proc = _run("no_such_benchmark")
    assert proc.returncode != 0 and "unknown benchmark" in proc.stderr
