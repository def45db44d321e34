"""The benchmark scripts run end to end on the CPU (their figures are not asserted, only their form)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def _run(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=BENCH)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_multiproc_sums_processes(tmp_path):
    out = tmp_path / "mp.json"
    proc = _run("bench_multiproc.py", "--device", "cpu", "--procs", "1,2", "--batch", "1", "--duration", "0.3",
                "--out", "device,host", "--json", str(out))
    rows = json.loads(out.read_text())["rows"]
    assert [(r["out"], r["procs"]) for r in rows] == [("device", 1), ("device", 2), ("host", 1), ("host", 2)]
    for r in rows:
        assert r["clips"] >= r["procs"] and r["clips/s"] > 0 and r["mode"] == "image_to_clips"
        assert r["surface"] == "default"
    assert "| mode | out | surface | procs |" in proc.stdout


def test_pipeline_stages_add_up(tmp_path):
    out = tmp_path / "pipe.json"
    _run("bench_pipeline.py", "--devices", "cpu", "--cpu-batches", "1", "--repeat", "2", "--json", str(out), timeout=600)
    rows = json.loads(out.read_text())["rows"]
    stages = [r for r in rows if "plan" in r]
    assert stages, rows
    for r in stages:
        parts = r["plan"] + r["launches"] + r["to host"] + r["clips"]
        # Medians of the parts need not sum to the median of the total exactly; within 25 %.
        assert 0.75 * r["total"] <= parts <= 1.25 * r["total"]
    assert any(r["pipeline"].startswith("clips_to_clips") for r in rows)
