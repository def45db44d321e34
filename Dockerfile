# puzzles-warp augmentation service, meant to run as a sidecar next to a training job.
# Build:  docker build -t puzzles-warp .      Run: docker run --gpus 1 puzzles-warp
# Every setting is an environment variable PUZZLES_WARP_<NAME> (see server/README.md).
FROM nvidia/cuda:12.6.3-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/venv/bin:$PATH \
    WARP_CACHE_PATH=/opt/warp-cache

RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/venv \
 && useradd --create-home --uid 10001 --user-group puzzles \
 && mkdir -p /opt/warp-cache \
 && chown puzzles:puzzles /opt/warp-cache

COPY pyproject.toml README.md /src/
COPY puzzles_warp /src/puzzles_warp
COPY kernels /src/kernels
COPY server /src/server
RUN pip install --no-cache-dir /src && rm -rf /src

USER puzzles

# Fill Warp's kernel cache now: compile every kernel and make a warm-up clip on the devices this
# build can see. Kernels for a GPU the build cannot see compile at the first start, before
# /readyz answers 200.
RUN python -m puzzles_warp.server --warmup-only --device auto

# Loopback only: the trainer in the same pod (or `docker run --network container:...`) reaches it.
ENV PUZZLES_WARP_HOST=127.0.0.1 \
    PUZZLES_WARP_PORT=8000 \
    PUZZLES_WARP_DEVICE=auto
EXPOSE 8000

HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as u; u.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('PUZZLES_WARP_PORT', '8000'), timeout=4)"]

# Settings come from the environment (above, or -e / the pod spec); flags after the image name
# (docker run puzzles-warp --queue-size 256) are appended and win over the environment.
ENTRYPOINT ["python", "-m", "puzzles_warp.server"]
