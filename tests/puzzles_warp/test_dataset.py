"""ClipDataset: DUSt3R view lists from the service, in a torch DataLoader with two workers, seeded
per worker and epoch so that no two workers (or epochs) make the same clip; torch stays optional."""

from __future__ import annotations

import http.server
import itertools
import json
import pickle
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from puzzles_warp import Augmentor, codec  # noqa: E402
from puzzles_warp import dataset as dataset_mod  # noqa: E402
from puzzles_warp.client import Client, NotFound  # noqa: E402
from puzzles_warp.dataset import ClipDataset  # noqa: E402
from puzzles_warp.rng import stream_seed  # noqa: E402
from puzzles_warp.samples import sample_frames  # noqa: E402
from puzzles_warp.types import Clip, View  # noqa: E402
from puzzles_warp.server.process import ServerProcess  # noqa: E402

PARAMS = {"num_views": 3, "resolution": [48, 48]}


@pytest.fixture(scope="module")
def server():
    proc = ServerProcess(["--device", "cpu"]).start()
    yield proc
    proc.close()


@pytest.fixture(scope="module")
def scenes():
    return [sample_frames(1, 96, 128, seed=21), sample_frames(2, 96, 128, seed=22)]


def _seeds(items) -> list[int]:
    return [int(views[0]["instance"].split("_")[0]) for views in items]


def test_two_workers_split_the_seed_space(server, scenes):
    ds = ClipDataset(server.url, scenes, PARAMS, seed=1000, clips_per_epoch=8, prefetch=2)
    loader = DataLoader(ds, batch_size=None, num_workers=2)
    epoch0 = list(loader)
    assert len(epoch0) == len(ds) == 8
    seeds0 = _seeds(epoch0)
    assert sorted(seeds0) == sorted(ds.seed_for(i, 0) for i in range(8))
    ds.set_epoch(1)
    epoch1 = list(DataLoader(ds, batch_size=None, num_workers=2))
    seeds1 = _seeds(epoch1)
    assert len(set(seeds1)) == 8 and not set(seeds0) & set(seeds1)
    # Each item is a DUSt3R view list; the DataLoader turned the arrays into float32 tensors.
    for views in epoch0:
        assert len(views) == 3
        for v in views:
            assert v["img"].shape == (3, 48, 48) and v["img"].dtype == torch.float32
            assert v["img"].min() >= -1 and v["img"].max() <= 1
            for k in ("depthmap", "camera_intrinsics", "camera_pose", "pts3d"):
                assert v[k].dtype == torch.float32, k
            assert torch.equal(v["valid_mask"], v["depthmap"] > 0)
            assert v["true_shape"].tolist() == [48, 48] and v["dataset"] == "puzzles"
    # Scenes alternate with the clip index: both were used.
    assert len({views[0]["label"] for views in epoch0}) == 2


def test_the_set_of_clips_does_not_depend_on_the_number_of_workers(server, scenes):
    ds = ClipDataset(server.url, scenes, PARAMS, seed=5, clips_per_epoch=4)
    two = {int(v[0]["instance"].split("_")[0]): v for v in DataLoader(ds, batch_size=None, num_workers=2)}
    one = {int(v[0]["instance"].split("_")[0]): v for v in ds}  # in this process, no DataLoader
    assert sorted(two) == sorted(one) == sorted(ds.seed_for(i) for i in range(4))
    for s in one:
        assert np.array_equal(two[s][0]["depthmap"].numpy(), one[s][0]["depthmap"])
        assert np.array_equal(two[s][-1]["img"].numpy(), one[s][-1]["img"])


def test_worker_indices_partition_an_epoch():
    ds = ClipDataset("http://127.0.0.1:1", ["a" * 32], seed=0, clips_per_epoch=10)
    for workers in (1, 2, 3, 4):
        parts = [list(ds.indices(w, workers)) for w in range(workers)]
        flat = [i for p in parts for i in p]
        assert sorted(flat) == list(range(10)) and len(flat) == len(set(flat))
    endless = ClipDataset("http://127.0.0.1:1", ["a" * 32], seed=3, clips_per_epoch=None)
    with pytest.raises(TypeError):
        len(endless)
    assert list(itertools.islice(endless.indices(1, 2), 3)) == [1, 3, 5]
    endless.set_epoch(2)
    assert endless.seed_for(0) == stream_seed(3, 2 * 2 ** 40)
    with pytest.raises(ValueError):
        ClipDataset("http://127.0.0.1:1", [], seed=0)
    with pytest.raises(ValueError):
        ds.set_epoch(-1)


def test_endless_stream_and_reupload_of_a_lost_scene(server, scenes):
    frames = scenes[0]
    with Client(server.url) as c:
        sid = c.upload_scene(frames)
    ds = ClipDataset(server.url, [frames], PARAMS, clips_per_epoch=None, prefetch=3)
    it = iter(ds)
    first = [next(it) for _ in range(3)]
    assert _seeds(first) == [ds.seed_for(i) for i in range(3)]
    with Client(server.url) as c:
        c.delete_scene(sid)
    # The prefetched clips were fetched before the delete; the next ones find the scene gone,
    # upload it again (same content, same id) and carry on.
    more = [next(it) for _ in range(4)]
    it.close()
    assert _seeds(more) == [ds.seed_for(i) for i in range(3, 7)] and more[-1][0]["label"] == sid


def test_importing_without_torch_fails_clearly_and_nothing_else_imports_torch():
    blocked = subprocess.run(
        [sys.executable, "-c", "import sys; sys.modules['torch'] = None\n"
         "try:\n    import puzzles_warp.dataset\nexcept ImportError as e:\n    print(e)\n"],
        capture_output=True, text=True, timeout=120)
    assert blocked.returncode == 0 and "needs PyTorch" in blocked.stdout, blocked.stdout + blocked.stderr
    clean = subprocess.run(
        [sys.executable, "-c",
         "import sys, puzzles_warp, puzzles_warp.client, puzzles_warp.codec, puzzles_warp.contact_sheet\n"
         "import puzzles_warp.server, puzzles_warp.server.app, puzzles_warp.server.run, puzzles_warp.server.routes.clips\n"
         "print('torch' in sys.modules)"],
        capture_output=True, text=True, timeout=120)
    assert clean.returncode == 0 and clean.stdout.strip() == "False", clean.stdout + clean.stderr


def test_two_base_seeds_give_unrelated_streams_and_seeds_stay_pinned():
    # seed=rank (or seed=1 for validation) must not reuse the clips of seed=0, as shifted counters
    # did (seed 0 of epoch 1 was seed 8 of epoch 0).
    a = ClipDataset("http://127.0.0.1:1", ["a" * 32], seed=0, clips_per_epoch=500)
    b = ClipDataset("http://127.0.0.1:1", ["a" * 32], seed=1, clips_per_epoch=500)
    sa = [a.seed_for(i, e) for e in range(3) for i in range(500)]
    sb = [b.seed_for(i, e) for e in range(3) for i in range(500)]
    assert len(set(sa)) == len(sa) == len(set(sb)) and not set(sa) & set(sb)
    assert all(0 <= s <= 2 ** 63 - 1 for s in sa + sb)
    # Pinned: a dataset's clips must not change between versions.
    assert [stream_seed(0, 0), stream_seed(0, 1), stream_seed(7, 10 ** 12)] == [
        2320643033211589025, 4878959675539535207, 6743393803236228876]


def _unshift(y: int, s: int) -> int:
    x = y
    for k in range(s, 63, s):
        x ^= y >> k
    return x


def test_a_base_seeds_stream_is_a_permutation_of_the_seed_space():
    # Each step of stream_seed is inverted here, so distinct counters can never share a seed.
    from puzzles_warp import rng

    M = 2 ** 63 - 1
    inv1, inv2 = pow(0xBF58476D1CE4E5B9, -1, 2 ** 63), pow(0x94D049BB133111EB, -1, 2 ** 63)
    gen = np.random.default_rng(0)
    for base in (0, 1, 12345, M):
        k1, k2 = (int(k) & M for k in rng.mix64(np.array([base, base ^ 0x5851F42D4C957F2D], dtype=np.uint64)))
        for counter in [0, 1, M] + [int(c) for c in gen.integers(0, M, 200, dtype=np.int64)]:
            x = _unshift(stream_seed(base, counter), 31)
            x = (((x * inv2) & M) - k2) & M
            x = _unshift((_unshift(x, 27) * inv1) & M, 31)
            assert (x - k1) & M == counter


def test_ranks_and_workers_partition_an_epoch_and_numpy_integers_are_accepted():
    N, R = 23, 3
    shards = [ClipDataset("http://127.0.0.1:1", ["a" * 32], seed=np.int64(4), clips_per_epoch=N, rank=np.int64(r),
                          world_size=R) for r in range(R)]
    per_rank = []
    for ds in shards:
        one = sorted(ds.indices(0, 1))
        for workers in (2, 3):
            parts = [list(ds.indices(w, workers)) for w in range(workers)]
            assert sorted(i for p in parts for i in p) == one  # a rank's clips do not depend on its workers
        assert len(ds) == len(one)
        per_rank.append(one)
    flat = [i for p in per_rank for i in p]
    assert sorted(flat) == list(range(N)) and len(flat) == len(set(flat))
    shards[0].set_epoch(np.int64(2))
    assert shards[0].epoch == 2
    for bad in (dict(rank=3, world_size=3), dict(rank=-1, world_size=2), dict(rank=0, world_size=0)):
        with pytest.raises(ValueError):
            ClipDataset("http://127.0.0.1:1", ["a" * 32], **bad)
    with pytest.raises(ValueError):
        shards[0].set_epoch(True)


def test_persistent_workers_follow_set_epoch_and_pickles_carry_the_epoch(server, scenes):
    ds = ClipDataset(server.url, scenes, PARAMS, seed=9, clips_per_epoch=4, prefetch=2)
    loader = DataLoader(ds, batch_size=None, num_workers=2, persistent_workers=True)
    seen = []
    for epoch in range(2):
        ds.set_epoch(epoch)
        seen.append(sorted(_seeds(loader)))
        assert seen[-1] == sorted(ds.seed_for(i, epoch) for i in range(4)), epoch
    assert not set(seen[0]) & set(seen[1])
    copy = pickle.loads(pickle.dumps(ds))
    assert copy.epoch == 1
    copy.set_epoch(5)
    assert ds.epoch == 1, "a pickled copy has an epoch of its own"


class _HangingServer(http.server.ThreadingHTTPServer):
    """Answers its first clip request with ``body``, then holds every request for ``hold_s``."""

    daemon_threads = True

    def __init__(self, body: bytes, hold_s: float):
        self.body, self.hold_s, self.served = body, hold_s, 0
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):
                self.rfile.read(int(self.headers.get("content-length", 0)))
                server.served += 1
                if server.served > 1:
                    time.sleep(server.hold_s)
                self.send_response(200)
                self.send_header("Content-Type", codec.CLIP_MEDIA_TYPE)
                self.send_header("Content-Length", str(len(server.body)))
                self.end_headers()
                self.wfile.write(server.body)

            def log_message(self, *args):
                pass

        super().__init__(("127.0.0.1", 0), Handler)


def test_a_loop_that_ends_early_does_not_wait_for_requests_in_flight():
    small = {"num_views": 1, "resolution": (8, 8)}
    body = codec.encode_clip(Augmentor("cpu").image_to_clip(sample_frames(1, 24, 32)[0], small, 0))
    srv = _HangingServer(body, hold_s=10.0)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        ds = ClipDataset(f"http://127.0.0.1:{srv.server_address[1]}", ["a" * 32], small, clips_per_epoch=None,
                         prefetch=3)
        it = iter(ds)
        assert len(next(it)) == 1
        t0 = time.monotonic()
        it.close()  # what break, an exception or the iterator's collection does
        assert time.monotonic() - t0 < 2.0  # the other requests hold for 10 s
    finally:
        srv.shutdown()
        srv.server_close()


def test_scenes_that_evict_each_other_from_a_small_cache_still_give_every_clip(server, scenes):
    with Client(server.url) as c:
        nbytes = max(c.scene(c.upload_scene(s))["device_bytes"] for s in scenes)
    small = ServerProcess(["--device", "cpu", "--cache-bytes", str(int(nbytes * 1.5))]).start()
    try:
        ds = ClipDataset(small.url, scenes, PARAMS, seed=2, clips_per_epoch=10, prefetch=4)
        got = list(ds)
        assert sorted(_seeds(got)) == sorted(ds.seed_for(i) for i in range(10))
    finally:
        small.close()


def test_a_cache_that_never_keeps_the_scene_gives_a_clear_error():
    class Thrashing:
        uploads = 0

        def clip(self, *args, **kwargs):
            raise NotFound(404, "scene_not_found", "gone", "scene_id")

        def upload_scene(self, frames):
            Thrashing.uploads += 1
            return "b" * 32

        def pause(self, seconds):
            pass

    ds = ClipDataset("http://127.0.0.1:1", [sample_frames(1, 24, 32)], clips_per_epoch=1)
    with pytest.raises(NotFound, match="--store"):
        ds._fetch(Thrashing(), ["b" * 32], 0, 0, dataset_mod._Uploads(1))
    assert Thrashing.uploads == dataset_mod.REUPLOAD_ATTEMPTS


_server_scene_id = codec.scene_id
"""The fake service's hash (tests count the client's calls of ``codec.scene_id``)."""


class _FakeService(http.server.ThreadingHTTPServer):
    """A service without Warp: it keeps uploaded scene ids (hashing bodies as the server does)
    and answers each clip request for a known scene with a clip of the shape asked for (flat
    depth, seed in its metadata), and 404 for any other; ``requests`` lists (method, path)."""

    daemon_threads = True

    def __init__(self, known=()):
        self.known, self.requests, self.lock = set(known), [], threading.Lock()
        self.slow_404_s = 0.0  # (holds each 404: every request in flight gets one before an upload)
        server = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def _answer(self, status: int, body: bytes, ctype: str = "application/json") -> None:
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def _unknown(self) -> None:
                time.sleep(server.slow_404_s)
                self._answer(404, b'{"error":{"code":"scene_not_found","message":"unknown scene","field":"scene_id"}}')

            def do_GET(self):
                with server.lock:
                    server.requests.append(("GET", self.path))
                sid = self.path.rsplit("/", 1)[-1]
                if sid not in server.known:
                    return self._unknown()
                self._answer(200, json.dumps({"id": sid}).encode())

            def do_POST(self):
                raw = self.rfile.read(int(self.headers.get("content-length", 0)))
                with server.lock:
                    server.requests.append(("POST", self.path))
                if self.path == "/v1/scenes":
                    sid = _server_scene_id(codec.decode_frames(raw))
                    server.known.add(sid)
                    return self._answer(201, json.dumps({"id": sid}).encode())
                if self.path.split("/")[3] not in server.known:
                    return self._unknown()
                req = json.loads(raw)
                m, (h, w) = req["params"]["num_views"], req["params"]["resolution"]
                depth, K = np.ones((h, w), np.float32), np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32)
                views = [View(rgb=np.zeros((h, w, 3), np.uint8), depth=depth, valid=depth > 0, K=K,
                              camera_pose=np.eye(4, dtype=np.float32), meta={}) for _ in range(m)]
                body = codec.encode_clip(Clip(views=views, meta={"seed": req["seed"]}))
                self._answer(200, body, codec.CLIP_MEDIA_TYPE)

            def log_message(self, *args):
                pass

        super().__init__(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def close(self) -> None:
        self.shutdown()
        self.server_close()


def test_frame_scenes_are_hashed_once_and_uploaded_when_the_server_answers_404(monkeypatch):
    hashed = []
    scene_id = codec.scene_id
    monkeypatch.setattr(codec, "scene_id", lambda frames: hashed.append(1) or scene_id(frames))
    scenes = [sample_frames(1, 24, 32, seed=1), sample_frames(2, 24, 32, seed=2)]
    srv = _FakeService()
    try:
        ds = ClipDataset(srv.url, scenes, PARAMS, clips_per_epoch=4, prefetch=1)
        for epoch in range(3):
            ds.set_epoch(epoch)
            assert sorted(_seeds(ds)) == sorted(ds.seed_for(i, epoch) for i in range(4))
    finally:
        srv.close()
    # Hashed when the dataset was made, not again in each epoch's iterator; no scene was looked up
    # before its clips: each was uploaded once, when its first clip answered 404.
    assert len(hashed) == 2
    assert not [r for r in srv.requests if r[0] == "GET"]
    assert srv.requests.count(("POST", "/v1/scenes")) == 2 and srv.known == set(ds._ids)


def test_the_requests_in_flight_for_a_new_scene_upload_it_once():
    # Every request in flight gets its 404 before the first upload; each thread then took the
    # lock and uploaded the whole scene again (4 uploads for prefetch 4 against a real server).
    srv = _FakeService()
    srv.slow_404_s = 0.3
    try:
        ds = ClipDataset(srv.url, [sample_frames(1, 24, 32, seed=3)], PARAMS, clips_per_epoch=12, prefetch=6)
        assert sorted(_seeds(ds)) == sorted(ds.seed_for(i, 0) for i in range(12))
    finally:
        srv.close()
    clips = [r for r in srv.requests if r[0] == "POST" and r[1] != "/v1/scenes"]
    assert srv.requests.count(("POST", "/v1/scenes")) == 1
    assert len(clips) >= 12 + 5  # the first six 404 (in flight together), then all answered


def test_a_service_error_in_a_dataloader_worker_reaches_the_loop_as_itself():
    srv = _FakeService()  # knows no scene: every clip is 404
    try:
        ds = ClipDataset(srv.url, ["a" * 32], PARAMS, clips_per_epoch=2, prefetch=1)
        with pytest.raises(NotFound) as e:
            list(DataLoader(ds, batch_size=None, num_workers=1))
    finally:
        srv.close()
    assert (e.value.status, e.value.code, e.value.field) == (404, "scene_not_found", "scene_id")
    assert "DataLoader worker process 0" in str(e.value)


def test_rank_and_world_size_come_together():
    # One alone made every process the same shard: rank 0 of world_size.
    for one in (dict(world_size=4), dict(rank=1)):
        with pytest.raises(ValueError, match="together"):
            ClipDataset("http://127.0.0.1:1", ["a" * 32], clips_per_epoch=8, **one)
    assert ClipDataset("http://127.0.0.1:1", ["a" * 32], rank=3, world_size=4).rank == 3
