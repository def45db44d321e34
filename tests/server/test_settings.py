"""Settings: one pydantic-settings class, every field from the environment and the command line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from puzzles_warp.server import run
from puzzles_warp.server.settings import Settings


def test_defaults_are_safe(monkeypatch):
    import os

    for k in list(os.environ):
        if k.startswith("PUZZLES_WARP_"):
            monkeypatch.delenv(k)
    s = Settings()
    assert s.host == "127.0.0.1" and s.port == 8000 and s.device == "auto" and s.token is None
    assert s.store is None and s.worker_delay_ms == 0 and s.warmup


def test_every_setting_comes_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PUZZLES_WARP_PORT", "9123")
    monkeypatch.setenv("PUZZLES_WARP_DEVICE", "cuda:1")
    monkeypatch.setenv("PUZZLES_WARP_STORE", str(tmp_path))
    monkeypatch.setenv("PUZZLES_WARP_TOKEN", "s3cret")
    monkeypatch.setenv("PUZZLES_WARP_QUEUE_SIZE", "7")
    monkeypatch.setenv("PUZZLES_WARP_WARMUP", "false")
    monkeypatch.setenv("PUZZLES_WARP_BATCH_WINDOW_MS", "0.5")
    s = Settings()
    assert (s.port, s.device, s.store, s.queue_size, s.warmup, s.batch_window_ms) == (9123, "cuda:1", tmp_path, 7, False, 0.5)
    assert s.token.get_secret_value() == "s3cret" and "s3cret" not in repr(s)
    assert s.resolved_device() == "cuda:1"


def test_command_line_wins_over_the_environment(monkeypatch):
    monkeypatch.setenv("PUZZLES_WARP_PORT", "9123")
    monkeypatch.setenv("PUZZLES_WARP_ACCESS_LOG", "true")
    s, _ = run.load_settings(["--port", "9200", "--no-access-log", "--device", "cpu", "--max-views", "12"])
    assert (s.port, s.access_log, s.device, s.max_views) == (9200, False, "cpu", 12)
    s, _ = run.load_settings([])
    assert s.port == 9123 and s.access_log


def test_every_field_is_an_option_with_help():
    parser = run.build_parser()
    options = {a.dest: a for a in parser._actions}
    for name, field in Settings.model_fields.items():
        assert name in options, name
        assert field.description, f"{name} has no docstring"
        assert f"PUZZLES_WARP_{name.upper()}" in options[name].help


def test_switch_interval_is_the_serving_process_setting():
    """The serving entry points set it (checked in a real server process); building an app in
    process leaves the host's interpreter alone."""
    from puzzles_warp.server.app import create_app

    before = sys.getswitchinterval()
    s, _ = run.load_settings(["--device", "cpu", "--no-warmup", "--switch-interval-ms", "0.25"])
    create_app(s)
    assert sys.getswitchinterval() == before
    assert Settings().switch_interval_ms == 0.5 and Settings().pinned_idle_bytes == 512 << 20
    with pytest.raises(Exception):
        run.load_settings(["--switch-interval-ms", "0"])
    code = ("import sys; from puzzles_warp.server import run; "
            "run.uvicorn_config = lambda app, s, **k: (_ for _ in ()).throw(SystemExit(int(sys.getswitchinterval() * 1e6)))\n"
            "run.main(['--device', 'cpu', '--no-warmup', '--switch-interval-ms', '0.25'])")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 250, proc.stderr[-2000:]


@pytest.mark.parametrize("argv", [["--device", "gpu"], ["--port", "70000"], ["--queue-size", "0"], ["--port", "x"],
                                  ["--log-level", "loud"], ["--worker-stall-s", "0.5"]])
def test_invalid_settings_exit_2(argv, capsys):
    assert run.main(argv) == 2
    assert "invalid settings" in capsys.readouterr().err


def test_empty_token_means_no_token(monkeypatch):
    monkeypatch.setenv("PUZZLES_WARP_TOKEN", "")
    assert Settings().token is None


def test_warmup_only_compiles_and_exits(capsys):
    assert run.main(["--warmup-only", "--device", "cpu"]) == 0
    assert "warm-up on cpu done" in capsys.readouterr().out


def test_module_entry_point_help():
    out = subprocess.run([sys.executable, "-m", "puzzles_warp.server", "--help"], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).parent)
    assert out.returncode == 0 and "--max-body-bytes" in out.stdout and "PUZZLES_WARP_STORE" in out.stdout


def test_cpu_threads_default_to_the_cores_shared_by_the_http_workers(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    assert Settings().resolved_cpu_threads() == 8
    assert Settings(http_workers=3).resolved_cpu_threads() == 2
    assert Settings(http_workers=16).resolved_cpu_threads() == 1
    assert Settings(http_workers=16, cpu_threads=4).resolved_cpu_threads() == 4
    with pytest.raises(Exception):
        Settings(cpu_threads=0)
    # The serving entry point applies it (in a real process: it is process-wide).
    code = ("import sys; from puzzles_warp import kernels; from puzzles_warp.server import run; "
            "run.uvicorn_config = lambda app, s, **k: (_ for _ in ()).throw(SystemExit(kernels.cpu_threads()))\n"
            "run.main(['--device', 'cpu', '--no-warmup', '--cpu-threads', '3'])")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr[-2000:]


def test_the_stall_watch_is_on_for_cuda_devices_and_off_for_cpu_devices_unless_set():
    unset = Settings()
    assert unset.worker_stall_s is None
    assert unset.stall_limit_s("cuda:0") == 300.0 and unset.stall_limit_s("cpu,cuda:1") == 300.0
    assert unset.stall_limit_s("cpu") == 0.0
    assert Settings(worker_stall_s=20).stall_limit_s("cpu") == 20.0
    assert Settings(worker_stall_s=0).stall_limit_s("cuda:0") == 0.0
    assert run.load_settings(["--worker-stall-s", "45"])[0].worker_stall_s == 45.0


@pytest.mark.parametrize("name, default", [("box_candidates", 256), ("rotation_candidates", 32), ("coverage_samples", 24)])
def test_planning_knobs_are_capped_by_their_settings(name, default):
    from puzzles_warp.server.errors import ApiError
    from puzzles_warp.server.routes.clips import parse_clip_request

    s = Settings()
    assert getattr(s, f"max_{name}") == default
    base = {"num_views": 2, "resolution": [32, 32]}
    _, params = parse_clip_request({"seed": 0, "params": {**base, name: default}}, s)
    assert getattr(params, name) == default  # the limit itself is allowed
    with pytest.raises(ApiError) as e:
        parse_clip_request({"seed": 0, "params": {**base, name: default + 1}}, s)
    assert e.value.status == 422 and e.value.field == f"params.{name}" and str(default) in e.value.message
    s, _ = run.load_settings(["--device", "cpu", f"--max-{name.replace('_', '-')}", str(default + 8)])
    parse_clip_request({"seed": 0, "params": {**base, name: default + 8}}, s)  # configurable


@pytest.mark.parametrize("value", ["inf", "nan", "-inf"])
def test_non_finite_numbers_are_refused(monkeypatch, value):
    """Deadlines travel to the pipeline workers as JSON, which has no infinity: a setting that
    would arrive there as null is refused at startup instead."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="finite"):
        Settings(request_timeout_s=float(value))
    monkeypatch.setenv("PUZZLES_WARP_REQUEST_TIMEOUT_S", value)
    with pytest.raises(ValidationError, match="finite"):
        Settings()
