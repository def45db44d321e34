"""The sidecar packaging, tested without a Docker engine: the Dockerfile's ENTRYPOINT/CMD run as
written (on a free port) until /readyz answers, its HEALTHCHECK command judges that server, and
the Kubernetes pod example agrees with the settings and the image."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from puzzles_warp.server.process import ServerProcess, free_port
from puzzles_warp.server.settings import Settings

REPO = Path(__file__).resolve().parents[2]


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    out, buf = [], ""
    for line in (REPO / "Dockerfile").read_text().splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _env() -> dict[str, str]:
    env = {}
    for word, rest in _instructions():
        if word == "ENV":
            for item in shlex.split(rest):
                k, _, v = item.partition("=")
                env[k] = v
    return env


def _json_of(word: str) -> list[str]:
    args = [rest for w, rest in _instructions() if w == word]
    assert len(args) <= 1, f"several {word}"
    return json.loads(args[0]) if args else []


def _healthcheck() -> list[str]:
    (rest,) = [rest for w, rest in _instructions() if w == "HEALTHCHECK"]
    return json.loads(rest[rest.index("CMD") + 3:].strip())


def _container_env(port: int) -> dict[str, str]:
    """The container's environment here: the image's PUZZLES_WARP_* variables, the port changed to a
    free one, and ``python`` resolving to this interpreter (the image puts its venv first on PATH)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PUZZLES_WARP_")}
    env.update({k: v for k, v in _env().items() if k.startswith("PUZZLES_WARP_")})
    env["PUZZLES_WARP_PORT"] = str(port)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    return env


def test_dockerfile_is_minimal_and_right():
    ins = _instructions()
    words = [w for w, _ in ins]
    base = ins[0][1]
    assert ins[0][0] == "FROM" and base.startswith("nvidia/cuda:") and "-runtime-" in base
    user = [rest for w, rest in ins if w == "USER"]
    assert user and user[-1] not in ("root", "0")
    # The warm-up runs as that user (the cache is theirs) after the package is installed.
    warm = next(i for i, (w, rest) in enumerate(ins) if w == "RUN" and "--warmup-only" in rest)
    assert words.index("USER") < warm and any(w == "RUN" and "pip install" in r for w, r in ins[:warm])
    assert "WARP_CACHE_PATH" in _env()
    assert any("/readyz" in part for part in _healthcheck())
    for name in _env():
        if name.startswith("PUZZLES_WARP_"):
            assert name[len("PUZZLES_WARP_"):].lower() in Settings.model_fields, name
    assert _env()["PUZZLES_WARP_HOST"] == "127.0.0.1"
    assert _json_of("ENTRYPOINT")[:3] == ["python", "-m", "puzzles_warp.server"]
    ignore = [l.strip() for l in (REPO / ".dockerignore").read_text().splitlines() if l.strip() and not l.startswith("#")]
    assert ignore[0] == "*"
    copied = {p.rstrip("/") for w, rest in ins if w == "COPY" for p in rest.split()[:-1]}
    allowed = {p[1:].rstrip("/") for p in ignore if p.startswith("!")}
    assert copied == allowed, (copied, allowed)


def test_entrypoint_command_serves_and_healthcheck_judges_it():
    port = free_port()
    env = _container_env(port)
    command = _json_of("ENTRYPOINT") + _json_of("CMD")
    check = _healthcheck()
    with ServerProcess(command=command, env=env, port=port) as srv:
        import httpx

        r = httpx.get(srv.url + "/readyz", timeout=10)
        assert r.status_code == 200 and r.json()["device"] == "cpu"  # --device auto on a machine without a GPU
        assert subprocess.run(check, env=env, timeout=60).returncode == 0
        for probe in _pod_probes():
            assert subprocess.run(probe, env=env, timeout=60).returncode == 0, probe
        srv.stop()
    assert subprocess.run(check, env=env, timeout=60, stderr=subprocess.DEVNULL).returncode != 0


def _pod():
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load((REPO / "deploy" / "pod.yaml").read_text())


def _pod_probes() -> list[list[str]]:
    try:
        import yaml  # noqa: F401
    except ImportError:
        return []
    (sidecar,) = _pod()["spec"]["initContainers"]
    return [sidecar[p]["exec"]["command"] for p in ("startupProbe", "readinessProbe", "livenessProbe")]


def test_pod_example_agrees_with_the_image_and_settings():
    pod = _pod()
    assert pod["kind"] == "Pod"
    (sidecar,) = pod["spec"]["initContainers"]
    (trainer,) = pod["spec"]["containers"]
    assert sidecar["restartPolicy"] == "Always"
    env = {e["name"]: e for e in sidecar["env"]}
    for name in env:
        assert name.startswith("PUZZLES_WARP_") and name[len("PUZZLES_WARP_"):].lower() in Settings.model_fields, name
    assert env["PUZZLES_WARP_HOST"]["value"] == "127.0.0.1"
    port = env["PUZZLES_WARP_PORT"]["value"]
    trainer_env = {e["name"]: e for e in trainer["env"]}
    assert trainer_env["PUZZLES_WARP_URL"]["value"] == f"http://127.0.0.1:{port}"
    assert trainer_env["PUZZLES_WARP_TOKEN"]["valueFrom"] == env["PUZZLES_WARP_TOKEN"]["valueFrom"]
    assert sidecar["startupProbe"]["exec"]["command"] == _healthcheck()
    assert sidecar["readinessProbe"]["exec"]["command"] == _healthcheck()
    assert "/healthz" in " ".join(sidecar["livenessProbe"]["exec"]["command"])
    assert pod["spec"]["terminationGracePeriodSeconds"] > float(env["PUZZLES_WARP_DRAIN_TIMEOUT_S"]["value"])
    assert sidecar["securityContext"]["runAsNonRoot"] and sidecar["securityContext"]["runAsUser"] != 0
    mounts = {m["name"]: m["mountPath"] for m in sidecar["volumeMounts"]}
    assert env["PUZZLES_WARP_STORE"]["value"] == mounts["scenes"]
    settings = Settings(**{name[len("PUZZLES_WARP_"):].lower(): e["value"] for name, e in env.items() if "value" in e})
    if settings.pipeline_workers:
        # Their exchange directory is on /dev/shm: a memory-backed volume there, not the 64 MiB default.
        volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
        (shm,) = [name for name, path in mounts.items() if path == "/dev/shm"]
        assert volumes[shm]["emptyDir"]["medium"] == "Memory"
        # The arenas and the page-locked staging of every worker fit in the memory limit with room.
        limit = sidecar["resources"]["limits"]["memory"]
        assert limit.endswith("Gi")
        per_worker = (settings.body_arena_mb << 20) + settings.pinned_idle_bytes
        assert settings.pipeline_workers * per_worker < int(limit[:-2]) * (1 << 30) / 2
        # Every worker may hold every hot scene: their caches together stay well inside one GPU
        # (a quarter of an 80 GB H100, for the contexts and the batches).
        assert settings.pipeline_workers * settings.cache_bytes <= 20 << 30
