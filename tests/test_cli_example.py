"""`rote ppscore --example`, run as a user would, in a subprocess."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import rote

PACKAGE_ROOT = str(Path(rote.__file__).resolve().parent.parent)  # the rote pytest imports


def run_rote(*args, timeout=120):
    env = dict(os.environ)
    env["PYTHONPATH"] = PACKAGE_ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["MPLBACKEND"] = "Agg"
    return subprocess.run(
        [sys.executable, "-m", "rote", *args], capture_output=True, text=True, env=env, timeout=timeout
    )


def test_example_runs_reports_auroc_and_writes_png(tmp_path):
    out = tmp_path / "example"
    proc = run_rote("ppscore", "--example", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    m = re.search(r"AUROC[^\n]*?:\s*([0-9]*\.[0-9]+)", proc.stdout)
    assert m, proc.stdout
    assert float(m.group(1)) >= 0.9, proc.stdout
    pngs = list(out.glob("*.png"))
    assert len(pngs) == 1, list(out.iterdir())
    data = pngs[0].read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000  # a real picture, not an empty canvas
    assert str(pngs[0].name) in proc.stdout  # the path is reported


def test_ppscore_without_example_is_a_clean_error(tmp_path):
    proc = run_rote("ppscore", "--out", str(tmp_path))
    assert proc.returncode != 0
    assert "--example" in proc.stderr
    assert "Traceback" not in proc.stderr
