"""benchmarks/loadtest.py: a short sweep end to end, and its refusal of anything but loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "loadtest.py"


@pytest.fixture(scope="module")
def loadtest(bench_script):
    return bench_script("loadtest")


def _sweep(tmp_path, *args: str) -> tuple[str, dict]:
    """Run a short spawned sweep on the CPU; its stdout and JSON result."""
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--spawn", "--device", "cpu", "--duration", "0.6", "--views", "2",
                           "--resolution", "32", "32", "--json", str(out), *args], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text())


def test_spawned_sweep_reports_every_level(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Earlier results\n")
    stdout, result = _sweep(tmp_path, "--levels", "1,3", "--depth-dtype", "float16", "--results", str(results),
                            "--results-label", "test run")
    assert "clips/s" in stdout and "p99 ms" in stdout
    assert [lvl["concurrency"] for lvl in result["levels"]] == [1, 3]
    assert result["depth_dtype"] == "float16" and result["params"] == {"num_views": 2, "resolution": [32, 32]}
    for lvl in result["levels"]:
        assert lvl["ok"] > 0 and lvl["errors"] == {} and lvl["clips_per_s"] > 0
        assert lvl["p50_ms"] <= lvl["p95_ms"] <= lvl["p99_ms"]
        assert lvl["requests"] == lvl["ok"] and lvl["mean_batch"] >= 1
        # The server's stages, from its Server-Timing header: each took time, none more than the whole.
        for stage in ("queue", "compute", "encode", "app"):
            assert 0 < lvl[f"server_{stage}_ms"] < lvl["p99_ms"]
        assert lvl["server_link_ms"] is None  # (own pipelines: no link to a pipeline worker)
        # The host's busy cores include the load generator's own.
        assert 0 < lvl["client_cores"] <= lvl["host_busy_cores"] + 0.25 <= os.cpu_count() + 0.25
        # The collector's pauses of the serving processes, per level.
        assert lvl["gc_ms_per_s"] > 0 and lvl["gc_full"] >= 0  # (young collections happen in any level)
    assert result["client"] == "raw"
    # --results appended a section: title and label, the host, the command, one table row per level.
    text = results.read_text()
    assert text.startswith("# Earlier results\n") and "### Service load test (`loadtest.py`) (test run) — " in text
    assert "Card: " in text and "--levels 1,3" in text and "Server: cpu, 1 HTTP process(es)" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| conc")]
    assert [row.split(" | ")[0] for row in rows] == ["| 1", "| 3"]


@pytest.mark.parametrize("client", ["raw", "httpx"])
def test_client_processes_split_the_level(tmp_path, client):
    _, result = _sweep(tmp_path, "--levels", "3", "--client-procs", "2", "--client", client)
    (lvl,) = result["levels"]
    assert result["client"] == lvl["client"] == client
    assert lvl["client_procs"] == 2 and lvl["concurrency"] == 3
    assert lvl["ok"] > 0 and lvl["errors"] == {} and lvl["requests"] == lvl["ok"]
    assert lvl["p50_ms"] <= lvl["p99_ms"] and lvl["mean_batch"] >= 1


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="the roles' cores are read from Linux's /proc")
def test_the_servers_cores_are_reported_by_role(tmp_path):
    stdout, result = _sweep(tmp_path, "--levels", "2", "--http-workers", "2", "--pipeline-workers", "1")
    (lvl,) = result["levels"]
    assert lvl["ok"] > 0 and lvl["errors"] == {}
    # Both roles worked; together, within what the whole host was seen to do.
    assert lvl["http_cores"] > 0 and lvl["pipe_cores"] > 0
    assert lvl["http_cores"] + lvl["pipe_cores"] <= lvl["host_busy_cores"] + 0.25
    assert "http cores" in stdout and "pipeline cores" in stdout


@pytest.mark.parametrize("url", ["http://10.0.0.1:8000", "http://example.com", "http://127.0.0.1.nip.io:8000",
                                 "ftp://127.0.0.1/", "http://0.0.0.0:8000", "file:///etc/passwd"])
def test_refuses_non_loopback_urls(url, loadtest, capsys):
    assert loadtest.main(["--url", url, "--levels", "1", "--duration", "0.1"]) == 2
    assert "only loopback" in capsys.readouterr().err


def test_loopback_detection_and_percentiles(loadtest):
    for url in ("http://127.0.0.1:8000", "http://127.9.9.9", "http://[::1]:8000/", "http://localhost:1"):
        assert loadtest.is_loopback_url(url), url
    xs = sorted(float(i) for i in range(1, 101))
    assert (loadtest.percentile(xs, 50), loadtest.percentile(xs, 95), loadtest.percentile(xs, 99)) == (50.0, 95.0, 99.0)
    assert loadtest.percentile([], 50) is None and loadtest.percentile([3.0], 99) == 3.0


def test_a_warm_up_runs_unmeasured_before_the_levels(tmp_path):
    # The warm-up's answers count in no level. Its length comes from LT_WARMUP here, the default of
    # --warmup (so that device_run.sh's runs of an older tree, which pass no such flag, take it too).
    results = tmp_path / "RESULTS.md"
    out = tmp_path / "result.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--spawn", "--device", "cpu", "--duration", "0.6", "--views", "2",
                           "--resolution", "32", "32", "--levels", "2", "--json", str(out), "--results", str(results)],
                          capture_output=True, text=True, timeout=180, env={**os.environ, "LT_WARMUP": "0.8"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    (lvl,) = result["levels"]
    assert result["warmup_s"] == 0.8 and lvl["concurrency"] == 2 and lvl["ok"] > 0
    assert "after 0.8 s of unmeasured load at the first" in results.read_text()
