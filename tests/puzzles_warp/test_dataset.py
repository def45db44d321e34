"""ClipDataset: DUSt3R view lists from the service, in a torch DataLoader with two workers, seeded
per worker and epoch so that no two workers (or epochs) make the same clip; torch stays optional."""

from __future__ import annotations

import itertools
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch.utils.data import DataLoader  # noqa: E402

from puzzles_warp.client import Client  # noqa: E402
from puzzles_warp.dataset import ClipDataset  # noqa: E402
from puzzles_warp.samples import sample_frames  # noqa: E402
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
    assert sorted(seeds0) == [ds.seed_for(i, 0) for i in range(8)] == list(range(1000, 1008))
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
    assert sorted(two) == sorted(one) == [5, 6, 7, 8]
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
    assert endless.seed_for(0) == 3 + 2 * 2 ** 40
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
    assert _seeds(first) == [0, 1, 2]
    with Client(server.url) as c:
        c.delete_scene(sid)
    # The prefetched clips were fetched before the delete; the next ones find the scene gone,
    # upload it again (same content, same id) and carry on.
    more = [next(it) for _ in range(4)]
    it.close()
    assert _seeds(more) == [3, 4, 5, 6] and more[-1][0]["label"] == sid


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
