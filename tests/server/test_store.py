"""--store: scenes survive a restart (loaded lazily), files are written atomically and checked."""

from __future__ import annotations

import concurrent.futures as cf
import errno
import os
import time

import httpx
import numpy as np
import pytest

from puzzles_warp import codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess
from puzzles_warp.server.settings import Settings
from puzzles_warp.server.store import SceneStore, is_scene_id


def test_restart_with_store_keeps_scenes(tmp_path, frames1, frames3, h):
    store = tmp_path / "scenes"
    args = ["--device", "cpu", "--store", str(store)]
    with ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as first:
        with httpx.Client(base_url=first.url, headers=h.AUTH, timeout=60) as c:
            ids = [h.upload(c, f).json()["id"] for f in (frames1, frames3)]
            before = [h.clip_request(c, sid, 5).content for sid in ids]
    files = sorted(p.name for p in store.iterdir())
    assert files == sorted(f"{sid}.safetensors" for sid in ids), files

    with ServerProcess(args, env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as second:
        with httpx.Client(base_url=second.url, headers=h.AUTH, timeout=60) as c:
            for sid, f in zip(ids, (frames1, frames3)):
                s = c.get(f"/v1/scenes/{sid}").json()
                assert s["stored"] and not s["resident"] and s["num_frames"] == len(f)
            after = [h.clip_request(c, sid, 5).content for sid in ids]
            for a, b in zip(before, after):
                # Same clips after the restart. Arrays are compared to within float32 rounding: the
                # reloaded frames go through Frame validation once more, which re-projects each pose
                # rotation onto SO(3) and can move its last bits.
                ca, cb = codec.decode_clip(a), codec.decode_clip(b)
                for va, vb in zip(ca.views, cb.views):
                    assert va.meta["box"] == pytest.approx(vb.meta["box"], abs=1e-6)
                    np.testing.assert_allclose(va.camera_pose, vb.camera_pose, atol=1e-6)
                    np.testing.assert_allclose(va.K, vb.K, rtol=1e-6)
                    assert np.mean(va.rgb == vb.rgb) > 0.999
            assert c.get(f"/v1/scenes/{ids[0]}").json()["resident"]
            # A repeat upload of a stored scene is "already there".
            assert h.upload(c, frames1).status_code == 200
            assert c.delete(f"/v1/scenes/{ids[0]}").status_code == 204
            assert not (store / f"{ids[0]}.safetensors").exists()
            h.assert_error(c.get(f"/v1/scenes/{ids[0]}"), 404)


def test_corrupt_stored_scene_is_set_aside_not_served(tmp_path, frames1, h):
    store = tmp_path / "scenes"
    good = SceneStore(store)
    sid = codec.scene_id(codec.decode_frames(codec.encode_frames(frames1)))
    good.save(sid, codec.decode_frames(codec.encode_frames(frames1)))
    # A file whose content does not hash to its name (another scene under this id).
    other = "f" * 32
    good.save(other, sample_frames(1, 32, 32, seed=4))
    garbage = "e" * 32
    (store / f"{garbage}.safetensors").write_bytes(b"\x00" * 100)
    with ServerProcess(["--device", "cpu", "--store", str(store)], env={"PUZZLES_WARP_TOKEN": h.TOKEN}) as srv:
        with httpx.Client(base_url=srv.url, headers=h.AUTH, timeout=60) as c:
            assert h.clip_request(c, sid, 0).status_code == 200
            h.assert_error(h.clip_request(c, other, 0), 404, "scene_id")
            h.assert_error(h.clip_request(c, garbage, 0), 404, "scene_id")
            h.assert_error(c.get(f"/v1/scenes/{garbage}"), 404)
            assert h.server_errors(c.get("/metrics").text) == {}
    assert (store / f"{other}.corrupt").exists() and (store / f"{garbage}.corrupt").exists()


def test_store_writes_atomically_and_validates_ids(tmp_path, frames1):
    store = SceneStore(tmp_path)
    (tmp_path / ".tmp-leftover").write_bytes(b"partial")
    store = SceneStore(tmp_path)  # a restart removes leftovers of interrupted writes
    assert not (tmp_path / ".tmp-leftover").exists()
    frames = codec.decode_frames(codec.encode_frames(frames1))
    sid = codec.scene_id(frames)
    store.save(sid, frames)
    assert os.listdir(tmp_path) == [f"{sid}.safetensors"]
    assert store.ids() == [sid] and store.exists(sid)
    assert store.summary(sid) == {"num_frames": 1, "height": 120, "width": 160}
    loaded = store.load(sid, max_frames=4, max_pixels=1 << 20)
    assert np.array_equal(loaded[0].rgb, frames[0].rgb) and np.array_equal(loaded[0].depth, frames[0].depth)
    assert store.load("0" * 32, max_frames=4, max_pixels=1 << 20) is None
    for bad in ("../" + "0" * 29, "0" * 31, "0" * 33, "A" * 32, sid + "\0", "", "/etc/passwd", None):
        assert not is_scene_id(bad)
        with pytest.raises(ValueError):
            store.path(bad)
    assert store.delete(sid) and not store.delete(sid)


def test_ensure_writes_only_a_file_that_does_not_hold_the_frames(tmp_path, frames1):
    store = SceneStore(tmp_path)
    frames = codec.decode_frames(codec.encode_frames(frames1))
    sid = codec.scene_id(frames)
    assert store.ensure(sid, frames) and not store.ensure(sid, frames)
    path = store.path(sid)
    # safetensors writes its metadata map in hash order: another process may order the keys
    # otherwise, and that file holds the same frames.
    good = path.read_bytes()
    orders = [b'{"format":"puzzles-warp.frames","version":"1"}', b'{"version":"1","format":"puzzles-warp.frames"}']
    mine = next(o for o in orders if o in good)
    path.write_bytes(good.replace(mine, next(o for o in orders if o != mine)))
    assert not store.ensure(sid, frames)
    path.write_bytes(good[:-1])
    assert store.ensure(sid, frames) and store.load(sid, max_frames=4, max_pixels=1 << 20) is not None


def _stored(store_dir, frames) -> str:
    """Store ``frames`` as an upload of them would (their validated form), before or while a server
    runs: the scene id."""
    decoded = codec.decode_frames(codec.encode_frames(frames))
    sid = codec.scene_id(decoded)
    SceneStore(store_dir, clean=False).save(sid, decoded)
    return sid


@pytest.fixture(scope="module")
def slow_store(tmp_path_factory, h):
    """A server with a store whose every batch sleeps 1 s first (the documented testing aid), so that
    a clip is held in the worker's batch, and another queued behind it, while the test acts."""
    store = tmp_path_factory.mktemp("slow-store")
    proc = ServerProcess(["--device", "cpu", "--store", str(store), "--worker-delay-ms", "1000", "--batch-window-ms", "0"],
                         env={"PUZZLES_WARP_TOKEN": h.TOKEN}).start()
    proc.store = store
    yield proc
    proc.close()


def test_delete_is_not_undone_by_clips_of_the_scene_accepted_before_it(slow_store, h):
    # Stored, not resident (as after a restart or an eviction): each clip request reads the frames
    # from the store, and its batch prepares the scene from them after the DELETE has answered.
    sid = _stored(slow_store.store, sample_frames(1, 60, 80, seed=21))

    def clip(seed):
        with httpx.Client(base_url=slow_store.url, headers=h.AUTH, timeout=60) as c:
            return h.clip_request(c, sid, seed)

    with cf.ThreadPoolExecutor(2) as pool, httpx.Client(base_url=slow_store.url, headers=h.AUTH, timeout=60) as c:
        in_batch = pool.submit(clip, 1)
        time.sleep(0.4)  # in the worker's batch, which sleeps before it prepares the scene
        queued = pool.submit(clip, 2)
        time.sleep(0.3)  # queued behind it, with its frames
        assert c.delete(f"/v1/scenes/{sid}").status_code == 204
        assert not (slow_store.store / f"{sid}.safetensors").exists()
        # Both were accepted before the DELETE, so they are made; the scene stays deleted.
        assert [in_batch.result().status_code, queued.result().status_code] == [200, 200]
        h.assert_error(c.get(f"/v1/scenes/{sid}"), 404, code="scene_not_found")
        h.assert_error(h.clip_request(c, sid, 3), 404, code="scene_not_found")
        assert h.metric(c.get("/metrics").text, "puzzles_warp_resident_scenes") == 0


def test_an_upload_again_repairs_a_truncated_or_corrupt_stored_file(slow_store, h):
    # A file damaged on the disk keeps its header, so the scene still looks stored; it is found
    # corrupt only when it is loaded (after a restart, an eviction), and then it is gone.
    store = SceneStore(slow_store.store, clean=False)
    damages = {"truncated": lambda good: good[:-1000],
               "corrupt": lambda good: good[:-100] + bytes(b ^ 0xFF for b in good[-100:])}
    with httpx.Client(base_url=slow_store.url, headers=h.AUTH, timeout=60) as c:
        for seed, (name, damage) in enumerate(damages.items(), 22):
            frames = sample_frames(1, 60, 80, seed=seed)
            sid = _stored(slow_store.store, frames)
            path = store.path(sid)
            path.write_bytes(damage(path.read_bytes()))
            r = h.upload(c, frames)
            assert r.status_code == 200 and r.json()["stored"], (name, r.text)
            loaded = store.load(sid, max_frames=4, max_pixels=1 << 20)
            assert loaded is not None, f"the {name} file is still broken"
            want = codec.decode_frames(codec.encode_frames(frames))[0]
            assert np.array_equal(loaded[0].rgb, want.rgb) and np.array_equal(loaded[0].depth, want.depth)
            # An intact file is left alone.
            before = path.stat().st_mtime_ns
            assert h.upload(c, frames).status_code == 200 and path.stat().st_mtime_ns == before


def _failing(err: int):
    def fail(*args, **kwargs):
        raise OSError(err, os.strerror(err))

    return fail


def test_an_upload_the_store_cannot_hold_is_answered_507_and_not_kept(tmp_path, monkeypatch, h):
    settings = Settings(device="cpu", store=tmp_path / "store", warmup=False)
    frames = sample_frames(1, 60, 80, seed=24)
    with h.app_server(settings) as (url, service), httpx.Client(base_url=url, timeout=60) as c:
        with monkeypatch.context() as m:
            m.setattr(SceneStore, "save", _failing(errno.ENOSPC))
            h.assert_error(h.upload(c, frames), 507, code="insufficient_storage")
            sid = codec.scene_id(codec.decode_frames(codec.encode_frames(frames)))
            # The upload failed: the scene is neither stored nor served from memory.
            assert not service.executor.has_scene(sid)
            h.assert_error(c.get(f"/v1/scenes/{sid}"), 404, code="scene_not_found")
            h.assert_error(h.clip_request(c, sid, 0), 404, code="scene_not_found")
            h.assert_error(h.upload(c, frames), 507, code="insufficient_storage")
        r = h.upload(c, frames)  # room again
        assert r.status_code == 201 and r.json()["stored"] and r.json()["resident"], r.text
        assert h.clip_request(c, sid, 0).status_code == 200


def test_a_store_that_cannot_be_changed_or_read_answers_503_and_nothing_changes(tmp_path, monkeypatch, h):
    settings = Settings(device="cpu", store=tmp_path / "store", warmup=False, retry_after_s=2)
    with h.app_server(settings) as (url, service), httpx.Client(base_url=url, timeout=60) as c:
        sid = h.upload(c, sample_frames(1, 60, 80, seed=25)).json()["id"]
        with monkeypatch.context() as m:  # a read-only store (remounted, a full quota, ...)
            m.setattr(SceneStore, "delete", _failing(errno.EROFS))
            r = c.delete(f"/v1/scenes/{sid}")
            h.assert_error(r, 503, None, "store_unavailable")
            assert r.headers["retry-after"] == "2"
        body = c.get(f"/v1/scenes/{sid}").json()
        assert body["resident"] and body["stored"], body  # the DELETE changed nothing
        assert h.clip_request(c, sid, 0).status_code == 200
        # Stored but not resident (an eviction), and its file cannot be read:
        assert service.executor.drop_scene(sid)
        with monkeypatch.context() as m:
            m.setattr(SceneStore, "load", _failing(errno.EACCES))
            for seed in (1, 2):
                r = h.clip_request(c, sid, seed)
                h.assert_error(r, 503, None, "store_unavailable")
                assert r.headers["retry-after"] == "2"
        assert h.clip_request(c, sid, 1).status_code == 200  # readable again
        assert c.delete(f"/v1/scenes/{sid}").status_code == 204
        h.assert_error(c.get(f"/v1/scenes/{sid}"), 404)
        assert h.faults(c.get("/metrics").text) == {}
