"""Every setting of the service, from the command line or the environment (prefix ``PUZZLES_WARP_``).

One pydantic-settings class is the single source: ``run.main`` builds its command-line options from
these fields (``--max-body-bytes`` for ``max_body_bytes``), and each field is also read from the
environment (``PUZZLES_WARP_MAX_BODY_BYTES``). Command-line values win over the environment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

_DEVICE = r"(cpu|cuda(:[0-9]+)?)"
_DEVICES_PATTERN = rf"^(all|{_DEVICE}(,{_DEVICE})*)$"

MiB = 1 << 20
GiB = 1 << 30


class Settings(BaseSettings):
    """Service settings. Field docstrings are the ``--help`` text."""

    model_config = SettingsConfigDict(
        # Finite numbers only: deadlines and sizes travel to the pipeline workers as JSON, which
        # has no infinity (a 1e9-second timeout is "never").
        env_prefix="PUZZLES_WARP_", extra="forbid", frozen=True, use_attribute_docstrings=True,
        allow_inf_nan=False,
    )

    # --- network ------------------------------------------------------------------------------
    host: str = "127.0.0.1"
    """Address to bind. Loopback by default: a sidecar shares localhost with its trainer."""

    port: int = Field(8000, ge=0, le=65535)
    """TCP port (0 picks a free one)."""

    token: SecretStr | None = None
    """Bearer token required on every /v1 route (prefer the environment over the command line,
    which other users can read in the process list). Unset: no authentication."""

    timeout_keep_alive_s: int = Field(60, ge=1, le=3600)
    """Seconds an idle keep-alive connection stays open (trainers keep theirs open)."""

    body_timeout_s: float = Field(30.0, gt=0.0, le=3600.0)
    """A request body that stops arriving for this long (no byte in that time) is refused with 408
    and the connection closed: a stalled or hostile client must not hold a connection and its
    partial body forever."""

    header_timeout_s: float = Field(20.0, ge=0.0, le=3600.0)
    """A request's headers must arrive within this many seconds of the connection's opening, of the
    request's first byte, or of any byte after a response that starts no request, else 408 and the
    connection is closed: without it a client that sends nothing, or a header line now and then,
    holds a connection and its descriptor forever. 0: no limit."""

    max_header_bytes: int = Field(64 * 1024, ge=1024, le=16 * MiB)
    """Longest request line and headers of a request, in bytes; longer ones are answered 431 and the
    connection is closed."""

    max_connections: int = Field(1024, ge=1, le=1_000_000)
    """Open connections each serving process holds; one beyond it is answered 503 with Retry-After
    and closed. The process raises its open-file limit to fit (within the hard limit)."""

    access_log: bool = False
    """Log every request (uvicorn's access log). Off by default: the hot path is many small requests."""

    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    """Log level of the server and of uvicorn."""

    http_workers: int = Field(1, ge=1, le=256)
    """HTTP worker processes. 1: one process does everything. N > 1: a supervisor binds the port and
    runs N copies of the whole service (each with its own executor on all of --devices, its own
    --queue-size, --max-batch and --cache-bytes) sharing the port and the scene store (a private
    temporary one when --store is unset); it forwards SIGTERM/SIGINT and restarts a child that dies."""

    pipeline_workers: int = Field(0, ge=0, le=256)
    """Pipeline worker processes shared by all HTTP worker processes. 0: each HTTP process runs its
    own pipeline (batches hold only the requests it accepted). P > 0: a supervisor starts P worker
    processes, each owning the Warp pipeline of one device of --devices (in turn), and the HTTP
    processes send every job to one of them, so that a batch gathers the requests of all HTTP
    processes; the workers also encode the bodies. --queue-size, --max-batch and --cache-bytes then
    apply to each pipeline worker (and --queue-size also bounds each HTTP process's jobs in flight)."""

    body_arena_mb: int = Field(256, ge=0, le=1 << 20)
    """With --pipeline-workers: MiB of shared memory each pipeline worker builds clip bodies in and
    the HTTP processes copy them out of, reused from body to body (a body that finds no room, and
    every contact sheet, goes through a file of the exchange directory instead; 0: always files,
    about 2 ms slower a body of 2.8 MB). It is reserved at start and counts against the
    container's memory limit, P times; a body is held from its batch until it is copied out."""
    body_copy_thread: bool = False
    """With --pipeline-workers: each worker copies its bodies' images into the arena on a thread of
    its own (NumPy copies without the GIL, beside its next batch's planning) and answers a job
    once that copy is done; off (the default): on the worker thread, as it encodes each body. Off
    measured as fast or faster on two GPU hosts, with ~2.5 ms less of a clip's round trip: each
    hand-over to the copy thread waits for the GIL (benchmarks/RESULTS.md, session 17)."""

    body_placement: bool = True
    """With --pipeline-workers: each worker reserves a clip's body span before its batch's images
    leave the device and has them copied straight into it (on CUDA a DMA into the arena, which the
    worker page-locks), so that encoding writes only the header and the small tensors; off: the
    images go to page-locked staging first and encoding copies them into the span (2.8 MB a clip
    of 8 views of 224x224). Where the arena cannot be page-locked, the worker copies as when off."""

    http_reuse_port: bool = True
    """With several HTTP workers: the supervisor binds one listening socket per child on the port
    (SO_REUSEPORT), so that the kernel spreads new connections evenly over the children. Off (or
    where SO_REUSEPORT is missing): one socket shared by all children, as uvicorn's own --workers
    does, where a burst of new connections tends to land on a single child."""

    cuda_mps: bool = False
    """With several processes (--pipeline-workers, or --http-workers > 1): the supervisor starts a
    CUDA MPS control daemon of its own (pipe and log directories private to this server) before
    its children, which then share each GPU at once instead of by time slice; it is quit at exit.
    Needs nvidia-cuda-mps-control on PATH. Leave it off where the host already runs an MPS daemon
    for the container."""

    # --- device and scenes --------------------------------------------------------------------
    device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:[0-9]+)?)$")
    """Warp device of the worker: auto (first CUDA device, else CPU), cpu, cuda or cuda:N. The
    one-device form of --devices."""

    devices: str | None = Field(None, pattern=_DEVICES_PATTERN)
    """Warp devices, one worker each: a comma-separated list (cuda:0,cuda:1; a device may repeat,
    e.g. cpu,cpu), or all (every CUDA device; the CPU when there is none). It wins over --device; giving
    both is an error unless --device is auto or names the list's one device."""

    replicate_load: int = Field(4, ge=0)
    """With several devices: a clip of a resident scene goes to a worker that does not hold it (which
    prepares a replica) when the least-loaded holder has this many more jobs queued or running than
    that worker. 0 turns replication off."""

    store: Path | None = None
    """Directory keeping uploaded scenes on disk (safetensors, written atomically) so that a restarted
    server still serves them; loaded back lazily on a cache miss. Unset: scenes live only in memory."""

    cache_bytes: int = Field(8 * GiB, ge=1)
    """Device bytes of the resident scene cache (least recently used scenes are evicted beyond it)."""

    # --- input limits -------------------------------------------------------------------------
    max_body_bytes: int = Field(512 * MiB, ge=1024)
    """Largest upload body (scenes, one-shot clips); enforced while the body is read (413)."""

    max_json_bytes: int = Field(1 * MiB, ge=256)
    """Largest JSON body (clip requests)."""

    max_frames: int = Field(256, ge=1)
    """Most frames in one scene."""

    max_pixels: int = Field(4096 * 4096, ge=1)
    """Most pixels (H * W) of one uploaded frame."""

    max_views: int = Field(64, ge=1, le=1024)
    """Most views in one clip (params.num_views)."""

    max_resolution: int = Field(1024, ge=1, le=8192)
    """Largest side of a clip's views (params.resolution)."""

    max_box_candidates: int = Field(256, ge=1, le=4096)
    """Most candidate boxes a view (params.box_candidates). The planning of a clip, on the host of
    the worker that batches it, grows with views^2 x candidates: at 64 views, 4,096 candidates,
    256 rotation candidates and 64 coverage samples one clip planned for 0.73 s on the dev box
    (every request in its batch waits for it); at these three limits, 21 ms."""

    max_rotation_candidates: int = Field(32, ge=1, le=256)
    """Most rotation candidates a view (params.rotation_candidates); see ``max_box_candidates``."""

    max_coverage_samples: int = Field(24, ge=2, le=64)
    """Most coverage samples a side (params.coverage_samples); see ``max_box_candidates``."""

    max_clip_pixels: int = Field(16 * MiB, ge=1)
    """Most output pixels of one clip (num_views x H x W: 64 views of 512x512, or 16 of 1024x1024).
    A clip's memory in the worker and its body (~7 bytes a pixel in float32) grow with it; 8 views
    of 224x224 are 0.4 M."""

    # --- execution ----------------------------------------------------------------------------
    queue_size: int = Field(1024, ge=1)
    """Jobs waiting for the worker beyond which requests are refused with 429 and Retry-After."""

    max_batch: int = Field(64, ge=1)
    """Most queued jobs the worker takes into one batch."""

    max_batch_pixels: int = Field(32 * MiB, ge=1)
    """Most output pixels of the clips of one batch: a worker stops taking jobs into a batch before
    the next would pass it (it always takes one). 64 clips of 8 views of 224x224 are 25.7 M, so the
    hot path batches by ``max_batch``; large clips batch fewer at a time, which bounds a batch's
    memory."""

    batch_window_ms: float = Field(2.0, ge=0.0, le=1000.0)
    """How long an idle worker waits for more jobs once it holds one, before running the batch. A
    worker that finishes a batch with jobs queued runs them at once: they have waited already."""

    request_timeout_s: float = Field(30.0, gt=0.0)
    """Deadline of a job from its arrival; a job still queued past it is answered 504 without being
    computed. A request may ask for less with the header X-Request-Timeout-Ms."""

    worker_stall_s: float | None = Field(None, ge=0.0)
    """A device worker in one step for longer than this is taken as stuck (a hung device or driver
    call). A step is a scene preparation, one pipeline call of a batch's clips (with their scene's
    load and encoding), or the warm-up (whose limit is at least 900 s). /healthz and /readyz then
    answer 503 ``stalled``, so that a liveness probe restarts the container, and a supervisor
    (--http-workers > 1 or --pipeline-workers) kills the child, which is replaced once it has
    exited. 0: never. Unset: 300 s for a process with a CUDA device, never on CPU devices alone (one
    pipeline call of 64 clips of many large views can take minutes on a CPU)."""

    retry_after_s: int = Field(1, ge=0, le=3600)
    """Retry-After (seconds) sent with 429 and 503."""

    drain_timeout_s: float = Field(30.0, ge=0.0)
    """On SIGTERM: how long in-flight requests may take to finish before connections are closed."""

    pinned_idle_bytes: int = Field(512 << 20, ge=0)
    """Page-locked host memory each device worker keeps for reuse between batches (clips leave a
    GPU through it; 0: ordinary memory, slower). A batch whose outputs need a larger block is
    copied into ordinary memory. Page-locked memory cannot be swapped and counts against the
    container's memory limit: besides what is kept, the batches whose clips are still being
    encoded hold theirs; with --http-workers N, all of it N times per GPU."""

    switch_interval_ms: float = Field(0.5, gt=0.0, le=100.0)
    """Python's thread switch interval in each serving process (Python's own default: 5). The
    worker's planning, the encoding threads and the event loop share one interpreter; a shorter
    interval lets the loop take and answer requests while a batch is being planned (+30 % clips/s
    with 8 HTTP processes on an H100 host; benchmarks/RESULTS.md)."""

    gc_freeze: bool = True
    """Freeze the garbage collector's view of each serving process once it is ready (gc.freeze):
    the ~170,000 objects of its imports and warm-up are then never walked again. Without it, a
    full collection walks them all, 84-99 ms on a 2-core host, and every request the process holds
    waits for it. Pauses are on /metrics (puzzles_warp_gc_pause_seconds)."""

    cpu_threads: int | None = Field(None, ge=1, le=1024)
    """CPU devices only: threads each serving process splits a CPU kernel launch over (by view; the
    clips are the same for any value). Unset: the usable cores divided by --pipeline-workers, or
    by --http-workers without them."""

    warmup: bool = True
    """Compile every Warp kernel and make a warm-up clip before /readyz answers 200."""

    worker_delay_ms: float = Field(0.0, ge=0.0, le=60_000.0)
    """Testing aid: the worker sleeps this long before each batch (makes queue-full, deadline and
    drain behaviour deterministic in tests). Keep 0 in production."""

    fail_worker: str | None = Field(None, pattern=r"^[0-9]+(:[1-9][0-9]*)?(,[0-9]+(:[1-9][0-9]*)?)*$")
    """Testing aid, several devices only: K or K:N (comma-separated for several workers) makes worker
    K's device fail on its N-th batch (default 1; a scene upload is a batch, the warm-up is not). Its
    unanswered jobs move to the other workers. Keep unset in production."""

    @field_validator("token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, v):
        # An empty PUZZLES_WARP_TOKEN= in a manifest means "no token", not "the empty token".
        if v is None or (isinstance(v, str) and v == ""):
            return None
        return v

    @field_validator("devices", "fail_worker", mode="before")
    @classmethod
    def _lists_without_spaces(cls, v):
        # "cuda:0, cuda:1" reads naturally in a manifest; an empty variable means unset.
        if isinstance(v, str):
            v = "".join(v.split())
            return v or None
        return v

    @model_validator(mode="after")
    def _pool_without_fault_injection(self):
        if self.pipeline_workers and self.fail_worker:
            raise ValueError("fail_worker is for --devices workers inside one process, not for --pipeline-workers")
        return self

    @field_validator("worker_stall_s")
    @classmethod
    def _stall_limit_of_a_second_or_more(cls, v):
        # (Below a second, a child could be killed before it told the supervisor it started: that
        # reads as a startup failure.)
        if v is not None and 0 < v < 1:
            raise ValueError("worker_stall_s is 0 (no watch) or at least 1 second")
        return v

    @model_validator(mode="after")
    def _mps_for_several_processes(self):
        if self.cuda_mps and not self.supervised:
            raise ValueError("cuda_mps shares a GPU between processes: it needs --pipeline-workers or --http-workers > 1")
        return self

    @property
    def supervised(self) -> bool:
        """Whether a supervisor runs several processes (HTTP workers, pipeline workers or both)."""
        return self.http_workers > 1 or self.pipeline_workers > 0

    @model_validator(mode="after")
    def _one_device_choice(self):
        if self.devices is not None and self.device != "auto":
            listed = _normalise_list(self.devices)
            if listed != [_normalise(self.device)]:
                raise ValueError(f"device={self.device!r} and devices={self.devices!r} disagree: give --devices alone "
                                 "(--device is its one-device form)")
        return self

    def resolved_cpu_threads(self) -> int:
        """CPU launch threads of one serving process (see ``cpu_threads``)."""
        if self.cpu_threads is not None:
            return self.cpu_threads
        from puzzles_warp.kernels._common import usable_cores

        return max(1, usable_cores() // (self.pipeline_workers or self.http_workers))

    def stall_limit_s(self, device: str) -> float:
        """``worker_stall_s`` for a worker on ``device`` (a Warp device name, or several joined by
        commas): the setting when it is set, else :data:`CUDA_STALL_S` for CUDA devices and 0 (no
        watch) for CPU devices."""
        if self.worker_stall_s is not None:
            return self.worker_stall_s
        return CUDA_STALL_S if "cuda" in device else 0.0

    def resolved_device(self) -> str | None:
        """The device argument for :class:`puzzles_warp.Augmentor` (``None`` for auto)."""
        return None if self.device == "auto" else self.device

    def resolved_devices(self) -> list[str | None]:
        """One entry per worker: ``devices`` expanded (``all`` asks Warp for the CUDA devices), else
        ``[resolved_device()]``."""
        if self.devices is None:
            return [self.resolved_device()]
        if self.devices == "all":
            import warp as wp

            cuda = [str(d) for d in wp.get_cuda_devices()]
            return cuda or ["cpu"]
        return _normalise_list(self.devices)


CUDA_STALL_S = 300.0
"""``worker_stall_s`` of CUDA devices when it is not set."""


def _normalise(device: str) -> str:
    return "cuda:0" if device == "cuda" else device


def _normalise_list(devices: str) -> list[str]:
    return [_normalise(d) for d in devices.split(",")]
