"""``ClipDataset``: a torch IterableDataset of clips from the service, as DUSt3R view lists.

torch is optional for puzzles-warp; this is the only module that imports it.

Seeds: clip ``i`` of epoch ``e`` has seed ``seed + e * clips_per_epoch + i`` (an infinite dataset,
``clips_per_epoch=None``, uses ``seed + e * 2**40 + i``) and scene ``scenes[i % len(scenes)]``.
DataLoader worker ``w`` of ``W`` takes the indices ``i = w, w + W, w + 2W, ...``: no two workers make
the same clip, no two epochs repeat one, and the set of clips of an epoch does not depend on the
number of workers (only their order does).
"""

from __future__ import annotations

import collections
import itertools
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Iterator, Sequence

try:
    import torch  # noqa: F401
    from torch.utils.data import IterableDataset, get_worker_info
except ImportError as e:  # pragma: no cover - exercised in a subprocess without torch
    raise ImportError(
        "puzzles_warp.dataset needs PyTorch, which puzzles-warp does not install by itself: "
        "install the torch build for your machine (e.g. `pip install torch`, or `pip install 'puzzles-warp[torch]'`)."
    ) from e

from .client import Client, NotFound
from .params import ClipParams
from .rng import SEED_MAX
from .types import Frame

INFINITE_EPOCH_STRIDE = 1 << 40


class ClipDataset(IterableDataset):
    """Clips of one or more scenes, fetched from a running service.

    Args:
        url: the service's base URL.
        scenes: scene ids (already uploaded), or frame lists (or single frames) that each worker
            uploads when the server does not know them; evicted scenes given as frames are
            re-uploaded transparently.
        params: clip parameters for every clip.
        seed: base seed of the dataset (different bases give different streams).
        clips_per_epoch: clips per epoch (the dataset's length), or ``None`` for an endless stream.
        token: bearer token.
        prefetch: requests in flight per DataLoader worker (bounded read-ahead).
        depth_dtype: ``"float32"`` or ``"float16"`` on the wire (views always hold float32).
        dataset_name: the ``dataset`` string of the views.
        client_kwargs: extra :class:`~puzzles_warp.client.Client` arguments (timeout, retries).

    Yields:
        ``clip.to_dust3r_views()``: a list of ``num_views`` dicts (``img``, ``depthmap``,
        ``camera_intrinsics``, ``camera_pose``, ``pts3d``, ``valid_mask``, ``true_shape``, ...).

    Note:
        Call :meth:`set_epoch` before iterating a DataLoader each epoch; with
        ``persistent_workers=True`` the workers keep the epoch they were started with.
    """

    def __init__(self, url: str, scenes: Sequence[str | Frame | Sequence[Frame]], params: ClipParams | dict | None = None,
                 *, seed: int = 0, clips_per_epoch: int | None = 1024, token: str | None = None, prefetch: int = 4,
                 depth_dtype: str = "float32", dataset_name: str = "puzzles", client_kwargs: dict | None = None):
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
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
            raise ValueError(f"seed must be an integer in [0, {SEED_MAX}]")
        self.url = url
        self.params = ClipParams.parse(params)
        self.seed = seed
        self.clips_per_epoch = clips_per_epoch
        self.token = token
        self.prefetch = int(prefetch)
        self.depth_dtype = depth_dtype
        self.dataset_name = dataset_name
        self.client_kwargs = dict(client_kwargs or {})
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ValueError("epoch must be a non-negative integer")
        self.epoch = epoch

    def __len__(self) -> int:
        if self.clips_per_epoch is None:
            raise TypeError("an endless ClipDataset (clips_per_epoch=None) has no length")
        return self.clips_per_epoch

    def seed_for(self, index: int, epoch: int | None = None) -> int:
        """The seed of clip ``index`` of ``epoch`` (default: the current epoch)."""
        epoch = self.epoch if epoch is None else epoch
        stride = INFINITE_EPOCH_STRIDE if self.clips_per_epoch is None else self.clips_per_epoch
        s = self.seed + epoch * stride + index
        if s > SEED_MAX:
            raise OverflowError("seed space exhausted: lower the base seed or the epoch")
        return s

    def indices(self, worker: int = 0, num_workers: int = 1) -> Iterator[int]:
        """The clip indices of one DataLoader worker in the current epoch."""
        if self.clips_per_epoch is None:
            return itertools.count(worker, num_workers)
        return iter(range(worker, self.clips_per_epoch, num_workers))

    def __iter__(self) -> Iterator[list[dict[str, Any]]]:
        info = get_worker_info()
        worker, num_workers = (info.id, info.num_workers) if info is not None else (0, 1)
        epoch = self.epoch
        client = Client(self.url, self.token, **self.client_kwargs)
        pool = ThreadPoolExecutor(max_workers=self.prefetch, thread_name_prefix="clipdataset")
        pending: collections.deque[Future] = collections.deque()
        try:
            ids = [s if isinstance(s, str) else client.ensure_scene(s) for s in self._scenes]
            todo = self.indices(worker, num_workers)

            def fill() -> None:
                while len(pending) < self.prefetch:
                    i = next(todo, None)
                    if i is None:
                        return
                    pending.append(pool.submit(self._fetch, client, ids, i, epoch))

            fill()
            while pending:
                views = pending.popleft().result()
                fill()
                yield views
        finally:
            for f in pending:
                f.cancel()
            pool.shutdown(wait=True, cancel_futures=True)
            client.close()

    def _fetch(self, client: Client, ids: list[str], index: int, epoch: int) -> list[dict[str, Any]]:
        k = index % len(ids)
        seed = self.seed_for(index, epoch)
        try:
            clip = client.clip(ids[k], seed, self.params, depth_dtype=self.depth_dtype)
        except NotFound:
            source = self._scenes[k]
            if isinstance(source, str):
                raise
            # Evicted from a server without a store: upload again (same content, same id).
            ids[k] = client.upload_scene(source)
            clip = client.clip(ids[k], seed, self.params, depth_dtype=self.depth_dtype)
        return clip.to_dust3r_views(dataset=self.dataset_name)
