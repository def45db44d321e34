"""--store: scenes survive a restart (loaded lazily), files are written atomically and checked."""

from __future__ import annotations

import os

import httpx
import numpy as np
import pytest

from puzzles_warp import codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.process import ServerProcess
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
