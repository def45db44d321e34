"""``ClipDataset``: a torch IterableDataset of clips from the service, as DUSt3R view lists.

torch is optional for puzzles-warp; this is the only module that imports it.

Seeds: clip ``i`` of epoch ``e`` has seed ``rng.stream_seed(seed, e * clips_per_epoch + i)`` (an
infinite dataset, ``clips_per_epoch=None``, uses the counter ``e * 2**40 + i``) and scene
``scenes[i % len(scenes)]``. The stream is a permutation of the seed space keyed by the base seed:
no two (epoch, index) pairs share a seed, and two base seeds give unrelated streams (``seed=0`` and
``seed=1`` do not share clips, as shifted counters would).

Sharding: rank ``r`` of ``R`` (``torch.distributed``, or given) takes the indices ``i = r, r + R,
...``; its DataLoader worker ``w`` of ``W`` takes every ``W``-th of those, from the ``w``-th. No two
ranks or workers make the same clip, no two epochs repeat one, and the clips of a rank in an epoch
do not depend on the number of workers (only their order does).
"""

from __future__ import annotations

import collections
import itertools
import multiprocessing
import multiprocessing.context
import operator
import queue
import random
import threading
from concurrent.futures import Future
from typing import Any, Callable, Iterator, Sequence

try:
    import torch
    from torch.utils.data import IterableDataset, get_worker_info
except ImportError as e:  # pragma: no cover - exercised in a subprocess without torch
    raise ImportError(
        "puzzles_warp.dataset needs PyTorch, which puzzles-warp does not install by itself: "
        "install the torch build for your machine (e.g. `pip install torch`, or `pip install 'puzzles-warp[torch]'`)."
    ) from e

from .client import Client, NotFound, content_id
from .params import ClipParams
from .rng import SEED_MAX, stream_seed
from .types import Frame

INFINITE_EPOCH_STRIDE = 1 << 40
REUPLOAD_ATTEMPTS = 5
"""Uploads of an unknown (or evicted) frame scene for one clip before giving up: each is followed
by that clip's request, but scenes that evict each other from a too-small cache can still win the
race."""


class ClipDataset(IterableDataset):
    """Clips of one or more scenes, fetched from a running service.

    Args:
        url: the service's base URL.
        scenes: scene ids (already uploaded), or frame lists (or single frames), whose ids are
            computed here, once; a worker uploads such a scene when the server answers that it
            does not know it (never uploaded, or evicted), and asks for the clip again.
        params: clip parameters for every clip.
        seed: base seed of the dataset (different bases give unrelated streams).
        clips_per_epoch: clips per epoch over all ranks, or ``None`` for an endless stream.
        token: bearer token.
        prefetch: requests in flight per DataLoader worker (bounded read-ahead).
        depth_dtype: ``"float32"`` or ``"float16"`` on the wire (views always hold float32).
        dataset_name: the ``dataset`` string of the views.
        client_kwargs: extra :class:`~puzzles_warp.client.Client` arguments (timeout, retries,
            retry_for_s).
        rank, world_size: this process's shard of every epoch, both or neither; default:
            ``torch.distributed``'s rank and world size when it is initialised, else 0 and 1.

    Yields:
        ``clip.to_dust3r_views()``: a list of ``num_views`` dicts (``img``, ``depthmap``,
        ``camera_intrinsics``, ``camera_pose``, ``pts3d``, ``valid_mask``, ``true_shape``, ...).

    Note:
        Call :meth:`set_epoch` before iterating a DataLoader each epoch. The epoch lives in shared
        memory, so workers started once (``persistent_workers=True``) see it too.
    """

    def __init__(self, url: str, scenes: Sequence[str | Frame | Sequence[Frame]], params: ClipParams | dict | None = None,
                 *, seed: int = 0, clips_per_epoch: int | None = 1024, token: str | None = None, prefetch: int = 4,
                 depth_dtype: str = "float32", dataset_name: str = "puzzles", client_kwargs: dict | None = None,
                 rank: int | None = None, world_size: int | None = None):
        super().__init__()
        if isinstance(scenes, (str, Frame)):
            scenes = [scenes]
        scenes = list(scenes)
        if not scenes:
            raise ValueError("ClipDataset needs at least one scene")
        self._scenes: list[str | list[Frame]] = []
        for s in scenes:
            if isinstance(s, str):
                self._scenes.append(s)
            elif isinstance(s, Frame):
                self._scenes.append([s])
            else:
                frames = list(s)
                if not frames or not all(isinstance(f, Frame) for f in frames):
                    raise ValueError("each scene is a scene id, a Frame or a list of Frames")
                self._scenes.append(frames)
        if clips_per_epoch is not None and clips_per_epoch < 1:
            raise ValueError("clips_per_epoch must be positive or None")
        if prefetch < 1:
            raise ValueError("prefetch must be at least 1")
        seed = _integer(seed, "seed")
        if not 0 <= seed <= SEED_MAX:
            raise ValueError(f"seed must be an integer in [0, {SEED_MAX}]")
        if (rank is None) != (world_size is None):
            # One alone would make every process the same shard (rank 0 of N, say): all alike.
            raise ValueError("give rank and world_size together, or neither (torch.distributed's then)")
        if rank is None:
            rank, world_size = _distributed()
        rank, world_size = _integer(rank, "rank"), _integer(world_size, "world_size")
        if not 0 <= rank < world_size:
            raise ValueError(f"need 0 <= rank < world_size, got rank {rank} of {world_size}")
        self.url = url
        self.params = ClipParams.parse(params)
        self.seed = seed
        self.clips_per_epoch = clips_per_epoch
        self.token = token
        self.prefetch = int(prefetch)
        self.depth_dtype = depth_dtype
        self.dataset_name = dataset_name
        self.client_kwargs = dict(client_kwargs or {})
        self.rank, self.world_size = rank, world_size
        # Content ids once, here: a worker (of every epoch, unless persistent) gets them with the
        # dataset instead of encoding, decoding and hashing every scene before its first clip.
        self._ids = [s if isinstance(s, str) else content_id(s) for s in self._scenes]
        # Shared memory (no lock: one writer, and workers read it once per iteration), so that
        # DataLoader workers started once still follow set_epoch.
        self._epoch = multiprocessing.RawValue("q", 0)

    @property
    def epoch(self) -> int:
        return int(self._epoch.value)

    def set_epoch(self, epoch: int) -> None:
        epoch = _integer(epoch, "epoch")
        if epoch < 0:
            raise ValueError("epoch must be a non-negative integer")
        self._epoch.value = epoch

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        # To a DataLoader worker being started the shared value itself goes (spawn or forkserver);
        # to any other pickle (a checkpoint, another framework) its current value.
        if multiprocessing.context.get_spawning_popen() is None:
            state["_epoch"] = self.epoch
        return state

    def __setstate__(self, state: dict) -> None:
        if isinstance(state["_epoch"], int):
            state["_epoch"] = multiprocessing.RawValue("q", state["_epoch"])
        self.__dict__.update(state)

    def __len__(self) -> int:
        """Clips this rank yields in an epoch (``clips_per_epoch`` with one rank)."""
        if self.clips_per_epoch is None:
            raise TypeError("an endless ClipDataset (clips_per_epoch=None) has no length")
        return len(range(self.rank, self.clips_per_epoch, self.world_size))

    def seed_for(self, index: int, epoch: int | None = None) -> int:
        """The seed of clip ``index`` of ``epoch`` (default: the current epoch)."""
        epoch = self.epoch if epoch is None else epoch
        stride = INFINITE_EPOCH_STRIDE if self.clips_per_epoch is None else self.clips_per_epoch
        counter = epoch * stride + index
        if counter > SEED_MAX:
            raise OverflowError("seed space exhausted: lower the epoch")
        return stream_seed(self.seed, counter)

    def indices(self, worker: int = 0, num_workers: int = 1) -> Iterator[int]:
        """The clip indices of one DataLoader worker of this rank in an epoch."""
        start, step = self.rank + self.world_size * worker, self.world_size * num_workers
        if self.clips_per_epoch is None:
            return itertools.count(start, step)
        return iter(range(start, self.clips_per_epoch, step))

    def __iter__(self) -> Iterator[list[dict[str, Any]]]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        epoch = self.epoch
        client = Client(self.url, self.token, **self.client_kwargs)
        pool = _Fetchers(self.prefetch)
        pending: collections.deque[Future] = collections.deque()
        reupload = _Uploads(len(self._ids))
        try:
            # No upload up front: a scene the server does not know answers its first clip 404,
            # which uploads it (_fetch).
            ids = list(self._ids)
            todo = self.indices(worker, num_workers)

            def fill() -> None:
                while len(pending) < self.prefetch:
                    i = next(todo, None)
                    if i is None:
                        return
                    pending.append(pool.submit(self._fetch, client, ids, i, epoch, reupload))

            fill()
            while pending:
                views = pending.popleft().result()
                fill()
                yield views
        finally:
            # A loop that ends early (break, an exception, the iterator collected) does not wait
            # for the requests still in flight: they end their retries and finish in the
            # background (one attempt each, at most one request timeout); the last thread to
            # finish closes the connections.
            for f in pending:
                f.cancel()
            client.stop()
            pool.shutdown(then=client.close)

    def _fetch(self, client: Client, ids: list[str], index: int, epoch: int,
               reupload: "_Uploads") -> list[dict[str, Any]]:
        k = index % len(ids)
        seed = self.seed_for(index, epoch)
        seen = reupload.count[k]
        try:
            clip = client.clip(ids[k], seed, self.params, depth_dtype=self.depth_dtype)
        except NotFound:
            source = self._scenes[k]
            if isinstance(source, str):
                raise
            clip = self._reupload_and_fetch(client, ids, k, seed, source, reupload, seen)
        return clip.to_dust3r_views(dataset=self.dataset_name)

    def _reupload_and_fetch(self, client: Client, ids: list[str], k: int, seed: int, source: list[Frame],
                            reupload: "_Uploads", seen: int):
        """The clip of a frame scene the server does not know (not uploaded yet, evicted from a
        server without a store, or deleted): upload it (same content, same id) and ask again.
        Within this process the upload and its clip request go together under one lock, so that
        this worker's other threads cannot evict the scene in between; other processes still can,
        hence the attempts, with a jittered pause between them. A thread whose 404 came before
        another thread's upload (``seen``: the scene's upload count when it asked) asks again
        before uploading: the requests in flight at the start of an epoch upload a new scene once,
        not once each."""
        jitter = random.Random()
        for attempt in range(REUPLOAD_ATTEMPTS):
            with reupload.lock:
                if reupload.count[k] != seen:
                    seen = reupload.count[k]
                    try:
                        return client.clip(ids[k], seed, self.params, depth_dtype=self.depth_dtype)
                    except NotFound:
                        pass
                ids[k] = client.upload_scene(source)
                reupload.count[k] += 1
                seen = reupload.count[k]
                try:
                    return client.clip(ids[k], seed, self.params, depth_dtype=self.depth_dtype)
                except NotFound:
                    pass
            client.pause(0.05 * 2 ** attempt * (0.5 + jitter.random()))
        raise NotFound(404, "scene_not_found",
                       f"scene {ids[k]} was evicted again before its clip, {REUPLOAD_ATTEMPTS} times after uploading "
                       "it: the scenes in use do not fit the server's cache together; give the server a --store "
                       "or more --cache-bytes, or use fewer scenes at once", "scene_id")


class _Uploads:
    """One iterator's uploads of its frame scenes: a lock that its fetch threads take turns at,
    and how many times each scene was uploaded (read without the lock: a stale count only costs a
    repeated request)."""

    def __init__(self, num_scenes: int):
        self.lock = threading.Lock()
        self.count = [0] * num_scenes


class _Fetchers:
    """A fixed set of daemon threads running submitted calls into futures.

    Not a ``ThreadPoolExecutor``: the interpreter joins its threads at exit, so a DataLoader
    worker whose loop ended while a request hung would wait out that request before exiting
    (and the DataLoader its worker). Abandoned requests here end with the process."""

    def __init__(self, threads: int):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._threads = threads
        self._alive = threads
        self._lock = threading.Lock()
        self._then: Callable[[], None] | None = None
        for i in range(threads):
            threading.Thread(target=self._run, name=f"clipdataset-{i}", daemon=True).start()

    def submit(self, fn: Callable, *args: Any) -> Future:
        fut: Future = Future()
        self._jobs.put((fut, fn, args))
        return fut

    def shutdown(self, then: Callable[[], None]) -> None:
        """Let each thread exit after its current call (queued calls not yet started are
        expected to have been cancelled); the last one to exit calls ``then``."""
        self._then = then
        for _ in range(self._threads):
            self._jobs.put(None)

    def _run(self) -> None:
        try:
            while (job := self._jobs.get()) is not None:
                fut, fn, args = job
                if not fut.set_running_or_notify_cancel():
                    continue
                try:
                    fut.set_result(fn(*args))
                except BaseException as e:  # (delivered to the consumer, which re-raises it)
                    fut.set_exception(e)
        finally:
            with self._lock:
                self._alive -= 1
                last = self._alive == 0
            if last and self._then is not None:
                self._then()


def _integer(value: Any, name: str) -> int:
    """``value`` as an int: Python and NumPy integers, never bool."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got bool")
    try:
        return operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {type(value).__name__}") from None


def _distributed() -> tuple[int, int]:
    """(rank, world size) of an initialised ``torch.distributed`` group, else (0, 1)."""
    dist = getattr(torch, "distributed", None)
    if dist is not None and dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1
