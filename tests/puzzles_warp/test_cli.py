"""Command line (puzzles_warp.cli): demo and augment in-process and once through the installed
console script; readers of images, depth and poses; one-line errors with exit status 2."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from puzzles_warp import cli
from puzzles_warp.codec import decode_clip
from puzzles_warp.samples import sample_frames

SMALL = ["--size", "64x48", "--views", "3", "--device", "cpu"]


@pytest.fixture(scope="module")
def frames():
    return sample_frames(2, 120, 160, kind="orbit")


def write_pose_4x4(path: Path, T: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{x:.9g}" for x in row) for row in T) + "\n")


def write_pose_3x4(path: Path, T: np.ndarray) -> None:
    path.write_text("\n".join(", ".join(f"{x:.9g}" for x in row) for row in T[:3]) + "\n")


def write_pose_tum(path: Path, T: np.ndarray) -> None:
    """tx ty tz qx qy qz qw, the quaternion from OpenCV's axis-angle (independent of the reader)."""
    rvec, _ = cv2.Rodrigues(T[:3, :3].astype(np.float64))
    angle = float(np.linalg.norm(rvec))
    axis = rvec[:, 0] / angle if angle > 0 else np.array([1.0, 0.0, 0.0])
    q = np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])
    path.write_text(" ".join(f"{x:.12g}" for x in np.concatenate([T[:3, 3], q])) + "\n")


@pytest.fixture
def files(tmp_path, frames):
    """Colour PNGs, 16-bit depth PNGs in millimetres, poses in the three text formats."""
    out = {}
    for i, f in enumerate(frames):
        rgb = tmp_path / f"rgb{i}.png"
        dep = tmp_path / f"depth{i}.png"
        assert cv2.imwrite(str(rgb), f.rgb[:, :, ::-1])
        assert cv2.imwrite(str(dep), np.round(f.depth * 1000).astype(np.uint16))
        out[f"rgb{i}"], out[f"depth{i}"] = str(rgb), str(dep)
    T0, T1 = frames[0].pose.astype(np.float64), frames[1].pose.astype(np.float64)
    write_pose_4x4(tmp_path / "pose0.txt", T0)
    write_pose_tum(tmp_path / "pose1.txt", T1)
    write_pose_3x4(tmp_path / "pose0_3x4.txt", T0)
    out.update(pose0=str(tmp_path / "pose0.txt"), pose1=str(tmp_path / "pose1.txt"),
               pose0_3x4=str(tmp_path / "pose0_3x4.txt"))
    K = frames[0].K
    out["intrinsics"] = ["--fx", str(K[0, 0]), "--fy", str(K[1, 1]), "--cx", str(K[0, 2]), "--cy", str(K[1, 2])]
    return out


def check_outputs(out: Path, views: int, hw=(48, 64)):
    st, png = out / "clip.safetensors", out / "clip.png"
    assert st.is_file() and png.is_file()
    clip = decode_clip(st.read_bytes())
    assert len(clip) == views
    for v in clip.views:
        assert v.rgb.shape == hw + (3,) and v.depth.shape == hw
        assert np.all(np.isfinite(v.depth)) and v.valid.any()
    img = cv2.imdecode(np.frombuffer(png.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.ndim == 3
    return clip


def run_main(argv, capsys):
    rc = cli.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def assert_one_error_line(rc, err, *words):
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for w in words:
        assert w in lines[0]


# --------------------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------------------


def test_read_pose_formats_agree(files, frames):
    T0 = frames[0].pose.astype(np.float64)
    for name in ("pose0", "pose0_3x4"):
        np.testing.assert_allclose(cli.read_pose(files[name]), T0, atol=1e-8)
    # TUM: the quaternion reader against OpenCV's Rodrigues, written with 12 digits.
    np.testing.assert_allclose(cli.read_pose(files["pose1"]), frames[1].pose, atol=1e-7)


def test_read_pose_tum_known_quaternion(tmp_path):
    p = tmp_path / "q.txt"
    # 90 degrees about +z: (qx, qy, qz, qw) = (0, 0, sin 45, cos 45), not normalised on purpose.
    p.write_text("1 2 3 0 0 2 2")
    T = cli.read_pose(str(p))
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


@pytest.mark.parametrize("text, words", [("1 2 3", "expected 16, 12 or 7"), ("a b c", "numbers only"),
                                         ("0 0 0 0 0 0 0", "zero quaternion"), ("", "got 0")])
def test_read_pose_errors(tmp_path, text, words):
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(cli.CliError, match=words):
        cli.read_pose(str(p))
    with pytest.raises(cli.CliError, match="no such file"):
        cli.read_pose(str(tmp_path / "missing.txt"))


def test_read_image_variants(tmp_path, rng):
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[:, :, ::-1])
    np.testing.assert_array_equal(cli.read_image(str(tmp_path / "c.png")), rgb)
    # 16-bit colour is scaled to 8 bits (v / 257, rounded).
    cv2.imwrite(str(tmp_path / "c16.png"), (rgb[:, :, ::-1].astype(np.uint16) * 257))
    np.testing.assert_array_equal(cli.read_image(str(tmp_path / "c16.png")), rgb)
    # Grey repeats, alpha is dropped.
    cv2.imwrite(str(tmp_path / "g.png"), rgb[:, :, 0])
    np.testing.assert_array_equal(cli.read_image(str(tmp_path / "g.png")), np.repeat(rgb[:, :, :1], 3, 2))
    bgra = np.concatenate([rgb[:, :, ::-1], np.full((5, 7, 1), 9, np.uint8)], 2)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(cli.read_image(str(tmp_path / "a.png")), rgb)
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(cli.CliError, match="not a readable image"):
        cli.read_image(str(tmp_path / "junk.png"))


def test_read_depth_variants(tmp_path, rng):
    mm = rng.integers(0, 6000, (5, 7)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), mm)
    np.testing.assert_allclose(cli.read_depth(str(tmp_path / "d.png"), 1000.0), mm / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(cli.read_depth(str(tmp_path / "d.png"), 5000.0), mm / 5000.0, rtol=1e-6)
    metres = rng.uniform(0.5, 4, (5, 7)).astype(np.float32)
    np.save(tmp_path / "d.npy", metres)
    np.testing.assert_array_equal(cli.read_depth(str(tmp_path / "d.npy"), 1000.0), metres)  # floats: units
    np.save(tmp_path / "i.npy", mm.astype(np.int32))
    np.testing.assert_allclose(cli.read_depth(str(tmp_path / "i.npy"), 1000.0), mm / 1000.0, rtol=1e-6)
    np.save(tmp_path / "bad.npy", np.zeros((2, 2, 2)))
    with pytest.raises(cli.CliError, match="2-D"):
        cli.read_depth(str(tmp_path / "bad.npy"), 1000.0)
    cv2.imwrite(str(tmp_path / "d3.png"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(cli.CliError, match="one channel"):
        cli.read_depth(str(tmp_path / "d3.png"), 1000.0)


def test_read_depth_float_tiff_is_in_units(tmp_path):
    metres = np.full((4, 5), 2.5, np.float32)
    assert cv2.imwrite(str(tmp_path / "d.tiff"), metres)
    np.testing.assert_allclose(cli.read_depth(str(tmp_path / "d.tiff"), 1000.0), metres)


def test_size_parser():
    assert cli._size("64x48") == (48, 64)
    assert cli._size("224X224") == (224, 224)
    import argparse

    for bad in ("64", "64x", "x48", "64x48x2", "0x5", "-3x4", "axb"):
        with pytest.raises(argparse.ArgumentTypeError):
            cli._size(bad)


# --------------------------------------------------------------------------------------------------
# commands, in-process
# --------------------------------------------------------------------------------------------------


def test_demo(tmp_path, capsys):
    out = tmp_path / "demo"
    rc, stdout, err = run_main(["demo", *SMALL, "--seed", "3", "-o", str(out)], capsys)
    assert rc == 0, err
    clip = check_outputs(out, 3)
    assert clip.meta["seed"] == 3 and clip.meta["mode"] == "image_to_clips"
    assert "3 views of 48x64" in stdout and f"wrote {out / 'clip.safetensors'}" in stdout


def test_augment_single_frame(tmp_path, files, frames, capsys):
    out = tmp_path / "one"
    argv = ["augment", "--rgb", files["rgb0"], "--depth", files["depth0"], *files["intrinsics"],
            "--pose", files["pose0_3x4"], "-o", str(out), *SMALL]
    rc, stdout, err = run_main(argv, capsys)
    assert rc == 0, err
    clip = check_outputs(out, 3)
    assert clip.meta["mode"] == "image_to_clips" and clip.meta["source_size"] == [120, 160]
    assert clip.meta["params"]["resolution"] == [48, 64]
    # The pose file was read and used: unrotated views stand at the source's centre, or (fixed
    # intrinsics) moved from it by their dolly; the 3x4 text holds 9 digits (float32: ~1e-6 m).
    c0 = frames[0].pose[:3, 3]
    for v in clip.views:
        if v.meta["rotation"] is None:
            moved = np.linalg.norm(v.camera_pose[:3, 3] - c0)
            assert moved == pytest.approx(abs(v.meta["dolly"] or 0.0), abs=1e-5)
    # Same seed, same clip.
    rc2, _, _ = run_main(argv[:-len(SMALL)] + ["-o", str(tmp_path / "again"), *SMALL], capsys)
    again = decode_clip((tmp_path / "again" / "clip.safetensors").read_bytes())
    assert rc2 == 0
    for a, b in zip(clip.views, again.views):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.camera_pose, b.camera_pose)


def test_augment_two_frames_4x4_and_tum(tmp_path, files, capsys):
    out = tmp_path / "two"
    argv = ["augment", "--rgb", files["rgb0"], files["rgb1"], "--depth", files["depth0"], files["depth1"],
            *files["intrinsics"], "--pose", files["pose0"], files["pose1"], "-o", str(out), *SMALL]
    rc, _, err = run_main(argv, capsys)
    assert rc == 0, err
    clip = check_outputs(out, 3)
    assert clip.meta["mode"] == "clips_to_clips" and clip.meta["num_source_frames"] == 2
    assert len(clip.meta["overlap_matrix"]) == 2


def test_augment_params_file(tmp_path, files, capsys):
    p = tmp_path / "params.json"
    p.write_text('{"fixed_intrinsics_prob": 0.0, "rotation_prob": 0.0, "affine_prob": 0.0, "perspective_prob": 0.0}')
    out = tmp_path / "o"
    rc, _, err = run_main(["augment", "--rgb", files["rgb0"], "--depth", files["depth0"], *files["intrinsics"],
                           "--params", str(p), "-o", str(out), *SMALL], capsys)
    assert rc == 0, err
    clip = check_outputs(out, 3)
    assert all(v.meta["calibration"] == "varying" and v.meta["rotation"] is None for v in clip.views)


def test_params_file_sets_views_and_size_unless_the_flags_do(tmp_path, files, capsys):
    p = tmp_path / "params.json"
    p.write_text('{"num_views": 2, "resolution": [24, 40], "rotation_prob": 0.0}')
    base = ["augment", "--rgb", files["rgb0"], "--depth", files["depth0"], *files["intrinsics"], "--params", str(p)]
    rc, _, err = run_main(base + ["-o", str(tmp_path / "a")], capsys)
    assert rc == 0, err
    check_outputs(tmp_path / "a", 2, hw=(24, 40))
    rc, _, err = run_main(base + ["-o", str(tmp_path / "b"), "--views", "3", "--size", "32x16"], capsys)
    assert rc == 0, err
    check_outputs(tmp_path / "b", 3, hw=(16, 32))


@pytest.mark.parametrize("content, words", [
    (b'[1, 2]', "must be an object, got list"),
    (b'"fast"', "must be an object, got str"),
    (b'{"num_views": "\xff"}', "cannot read parameters JSON"),
    (b'{"num_views": ', "cannot read parameters JSON"),
])
def test_error_bad_params_file(tmp_path, files, capsys, content, words):
    p = tmp_path / "params.json"
    p.write_bytes(content)
    rc, _, err = run_main(["augment", "--rgb", files["rgb0"], "--depth", files["depth0"], *files["intrinsics"],
                           "--params", str(p), "-o", str(tmp_path / "o"), *SMALL], capsys)
    assert_one_error_line(rc, err, words)


# --------------------------------------------------------------------------------------------------
# errors: one line, exit status 2
# --------------------------------------------------------------------------------------------------


def test_error_bad_paths(tmp_path, files, capsys):
    base = ["augment", *files["intrinsics"], "-o", str(tmp_path / "o"), *SMALL]
    rc, _, err = run_main(base + ["--rgb", str(tmp_path / "nope.png"), "--depth", files["depth0"]], capsys)
    assert_one_error_line(rc, err, "nope.png", "no such file")
    rc, _, err = run_main(base + ["--rgb", files["rgb0"], "--depth", str(tmp_path / "nope.png")], capsys)
    assert_one_error_line(rc, err, "no such file")
    rc, _, err = run_main(base + ["--rgb", files["rgb0"], "--depth", files["depth0"], "--pose", str(tmp_path / "p.txt")], capsys)
    assert_one_error_line(rc, err, "p.txt", "no such file")
    rc, _, err = run_main(base + ["--rgb", files["rgb0"], "--depth", files["depth0"], "--params", str(tmp_path / "x.json")], capsys)
    assert_one_error_line(rc, err, "x.json")
    assert not (tmp_path / "o").exists()


def test_error_unreadable_image(tmp_path, files, capsys):
    junk = tmp_path / "junk.png"
    junk.write_bytes(os.urandom(200))
    rc, _, err = run_main(["augment", "--rgb", str(junk), "--depth", files["depth0"], *files["intrinsics"],
                           "-o", str(tmp_path / "o"), *SMALL], capsys)
    assert_one_error_line(rc, err, "junk.png", "not a readable image")


def test_error_mismatched_sizes(tmp_path, files, capsys):
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((60, 80), np.uint16))
    rc, _, err = run_main(["augment", "--rgb", files["rgb0"], "--depth", str(small), *files["intrinsics"],
                           "-o", str(tmp_path / "o"), *SMALL], capsys)
    assert_one_error_line(rc, err, "80x60", "160x120")


@pytest.mark.parametrize(
    "extra, words",
    [
        (["--rgb", "{rgb0}", "{rgb1}", "--depth", "{depth0}"], "2 --rgb files but 1 --depth"),
        (["--rgb", "{rgb0}", "{rgb1}", "--depth", "{depth0}", "{depth1}"], "several frames need a --pose"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--pose", "{pose0}", "{pose1}"], "1 --rgb files but 2 --pose"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--depth-scale", "0"], "--depth-scale must be a positive finite"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--depth-scale", "nan"], "--depth-scale must be a positive finite"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--depth-scale", "inf"], "--depth-scale must be a positive finite"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--views", "0"], "num_views"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--seed", "-1"], "seed"),
        (["--rgb", "{rgb0}", "--depth", "{depth0}", "--fx", "-5"], "frame 0: K must have positive focal"),
    ],
)
def test_error_bad_arguments(tmp_path, files, capsys, extra, words):
    extra = [e.format(**files) for e in extra]
    argv = ["augment", *files["intrinsics"], "-o", str(tmp_path / "o"), *SMALL, *extra]
    rc, _, err = run_main(argv, capsys)
    assert_one_error_line(rc, err, words)


def test_error_bad_pose_file(tmp_path, files, capsys):
    bad = tmp_path / "bad_pose.txt"
    bad.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0.5 1\n")  # last row not 0 0 0 1
    rc, _, err = run_main(["augment", "--rgb", files["rgb0"], "--depth", files["depth0"], *files["intrinsics"],
                           "--pose", str(bad), "-o", str(tmp_path / "o"), *SMALL], capsys)
    assert_one_error_line(rc, err, "frame 0", "last row")


def test_error_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, _, err = run_main(["demo", *SMALL, "-o", str(blocker / "sub")], capsys)
    assert_one_error_line(rc, err, "cannot write output")


def test_error_demo_frames(capsys, tmp_path):
    rc, _, err = run_main(["demo", *SMALL, "--frames", "0", "-o", str(tmp_path / "o")], capsys)
    assert_one_error_line(rc, err, "--frames must be at least 1")


@pytest.mark.parametrize("size", ["64y48", "0x5", "64x"])
def test_error_bad_size_exit_status(size, capsys):
    """A bad --size: exit status 2 and one error line naming the option and the value."""
    rc = cli.main(["demo", "--size", size])
    assert rc == 2
    err = capsys.readouterr().err
    assert "argument --size" in err and size in err


def test_bad_size_is_one_error_line(capsys):
    try:
        rc = cli.main(["demo", "--size", "64y48"])
    except SystemExit as e:
        rc = e.code
    assert_one_error_line(rc, capsys.readouterr().err, "--size")
    assert rc == 2


def test_bad_device_is_one_error_line(tmp_path, capsys):
    rc, _, err = run_main(["demo", "--size", "64x48", "--views", "3", "--device", "tpu7", "-o", str(tmp_path / "o")], capsys)
    assert_one_error_line(rc, err, "tpu7")


# --------------------------------------------------------------------------------------------------
# the installed console script
# --------------------------------------------------------------------------------------------------


def console_script() -> str:
    exe = Path(sys.executable).parent / "puzzles-warp"
    found = str(exe) if exe.is_file() else shutil.which("puzzles-warp")
    if not found:
        pytest.skip("puzzles-warp console script not installed")
    return found


def test_console_script_demo_and_error(tmp_path):
    exe = console_script()
    out = tmp_path / "demo"
    r = subprocess.run([exe, "demo", *SMALL, "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout
    check_outputs(out, 3)
    r = subprocess.run([exe, "augment", "--rgb", str(tmp_path / "missing.png"), "--depth", "x.png",
                        "--fx", "1", "--fy", "1", "--cx", "0", "--cy", "0", "-o", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")] == [f"error: {tmp_path / 'missing.png'}: no such file"]


def test_demo_through_the_service(tmp_path, capsys):
    """`demo --serve` starts the service on a loopback port, uploads with the client, fetches a clip."""
    from puzzles_warp.codec import decode_clip

    rc, out, err = run_main(["demo", "--size", "48x32", "--views", "3", "--device", "cpu", "--serve",
                             "-o", str(tmp_path / "o")], capsys)
    assert rc == 0, err
    assert "starting the service at http://127.0.0.1:" in out and "uploaded the scene as" in out
    clip = decode_clip((tmp_path / "o" / "clip.safetensors").read_bytes())
    assert len(clip.views) == 3 and clip.views[0].rgb.shape == (32, 48, 3)
    assert all(v.meta["agreement"]["agree_fraction"] == 1.0 for v in clip.views)
