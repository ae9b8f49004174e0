"""jaxnerf.capture: structure from motion on rendered views of the textured built-in
scene with known poses (a 360 orbit and a forward-facing arc), the layouts' conventions
without structure from motion, the video path, reproducibility and the errors.

The SfM tests need pycolmap (the test extra installs it): skipped without it, failed
under CI."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf import capture
from jaxnerf.errors import ConfigError, DataError
from jaxnerf.scenes import blender_reader, builtin, capture_layouts, llff_reader, ray_tracer, sfm

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
SIZE = 256
FOCAL = builtin.focal_from_image_size(SIZE)
QUIET = lambda *args: None  # noqa: E731


def _need_pycolmap():
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("pycolmap is not installed, and CI installs it (the test extra).")
        pytest.skip("pycolmap is not installed (pip install -e '.[test]').")


def _photo(pose: np.ndarray) -> np.ndarray:
    """The textured scene from a camera, on a grey backdrop, as 8-bit RGB."""
    rgba = ray_tracer.render_scene_image(pose, SIZE, SIZE, FOCAL, supersample=1, textured=True)
    rgb = rgba[..., :3] * rgba[..., 3:] + 0.5 * (1.0 - rgba[..., 3:])
    return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def _write_photos(folder: pathlib.Path, poses) -> pathlib.Path:
    folder.mkdir(parents=True)
    for k, pose in enumerate(poses):
        iio.imwrite(folder / f"view_{k:03d}.png", _photo(pose))
    return folder


ORBIT = [builtin.orbit_pose(2 * np.pi * k / 32, np.deg2rad(25 + 10 * np.sin(3 * k)))
         for k in range(32)]  # fmt: skip
ARC = [builtin.orbit_pose(np.deg2rad(-90 - 30 + 60 * k / 23), np.deg2rad(20 + 8 * np.sin(2 * k)))
       for k in range(24)]  # fmt: skip


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    _need_pycolmap()
    root = tmp_path_factory.mktemp("orbit")
    photos = _write_photos(root / "photos", ORBIT)
    report = capture.capture(root / "scene", images=photos, log=QUIET)
    return root, report


@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    _need_pycolmap()
    root = tmp_path_factory.mktemp("arc")
    photos = _write_photos(root / "photos", ARC)
    report = capture.capture(root / "scene", images=photos, log=QUIET)
    return root, report


def _index(name: str) -> int:
    return int(pathlib.Path(name).stem.split("_")[-1])


def _assert_recovered(estimated, true, focal):
    rotation, centre, _ = capture_layouts.pose_errors(estimated, true)
    distance = np.linalg.norm(true[:, :3, 3], axis=-1).mean()
    assert rotation.max() < 0.5, rotation
    assert centre.max() < 0.02 * distance, centre / distance
    assert abs(focal / FOCAL - 1) < 0.02, focal


@pytest.mark.slow
def test_a_360_orbit_registers_every_view_with_its_pose_and_focal(orbit):
    root, report = orbit
    assert report["images_registered"] == report["images_given"] == 32
    assert report["unregistered"] == [] and report["layout"] == "blender"
    assert report["mean_reprojection_error_px"] < 1.0
    # Read back with the project's reader: every view, in train or test.
    train = blender_reader.load_blender(root / "scene", "train")
    test = blender_reader.load_blender(root / "scene", "test")
    assert len(train.names) == 28 and len(test.names) == 4  # Every 8th held out.
    names = list(train.names) + list(test.names)
    estimated = np.concatenate([train.camera_to_worlds, test.camera_to_worlds]).astype(float)
    true = np.stack([ORBIT[_index(n)] for n in names])
    _assert_recovered(estimated, true, train.focal)
    # Normalised for the Blender presets: up is +z, the cameras stand 4 from the origin.
    assert np.linalg.norm(estimated[:, :3, 3], axis=-1) == pytest.approx(4.0, rel=0.05)
    assert estimated[:, :3, 1].mean(0) / np.linalg.norm(estimated[:, :3, 1].mean(0)) == (
        pytest.approx([0, 0, 1], abs=0.02)
    )


@pytest.mark.slow
def test_a_forward_facing_arc_becomes_an_llff_scene(arc):
    root, report = arc
    assert report["images_registered"] == 24 and report["layout"] == "llff"
    out = root / "scene"
    assert (out / "images_2").is_dir() and (out / "images_8").is_dir()
    raw = np.load(out / "poses_bounds.npy")
    files = sorted((out / "images").iterdir())
    estimated = llff_reader._llff_poses(raw, out / "poses_bounds.npy", files)
    true = np.stack([ARC[_index(f.name)] for f in files])
    _assert_recovered(estimated, true, raw[0, 14])
    # The scene's objects lie 2.7 to 5.5 from these cameras: the bounds hold them.
    scale = capture_layouts.pose_errors(estimated, true)[2]
    near, far = raw[:, 15] * scale, raw[:, 16] * scale
    assert np.all((near > 2.0) & (near < 3.6)) and np.all((far > 4.2) & (far < 6.5))
    split = llff_reader.load_llff(out, "train", factor=4)
    assert split.images.shape[1:] == (SIZE // 4, SIZE // 4, 3)


@pytest.mark.slow
def test_the_same_photos_captured_twice_give_the_same_scene(arc, tmp_path):
    root, first = arc
    again = capture.capture(tmp_path / "again", images=root / "photos", log=QUIET)
    drop = {"seconds", "sfm_seconds"}
    assert {k: v for k, v in again.items() if k not in drop} == {
        k: v for k, v in first.items() if k not in drop
    }
    np.testing.assert_array_equal(
        np.load(tmp_path / "again" / "poses_bounds.npy"),
        np.load(root / "scene" / "poses_bounds.npy"),
    )


@pytest.mark.slow
def test_a_video_of_the_views_gives_their_poses(arc, tmp_path):
    root, from_photos = arc
    video = tmp_path / "arc.mkv"
    frames = [iio.imread(p) for p in sorted((root / "photos").iterdir())]
    iio.imwrite(video, np.stack(frames), plugin="FFMPEG", fps=10, codec="ffv1")  # Lossless.
    report = capture.capture(tmp_path / "scene", video=video, num_frames=24, log=QUIET)
    assert report["matcher"] == "sequential" and report["frames_kept"] == 24
    assert report["images_registered"] == 24 and report["layout"] == "llff"
    raw = np.load(tmp_path / "scene" / "poses_bounds.npy")
    files = sorted((tmp_path / "scene" / "images").iterdir())
    estimated = llff_reader._llff_poses(raw, tmp_path / "scene" / "poses_bounds.npy", files)
    _assert_recovered(estimated, np.stack(ARC), raw[0, 14])
    photos = np.load(root / "scene" / "poses_bounds.npy")
    assert raw[:, 14] == pytest.approx(photos[:, 14], rel=0.01)  # The same focal length.


# --- Conventions, without structure from motion --------------------------------------


def test_true_poses_through_the_llff_writer_and_reader_are_the_identity(tmp_path):
    poses = np.stack(ARC[:6])
    bounds = np.tile([2.5, 5.5], (6, 1))
    rows = capture_layouts.llff_rows(poses, 48, 64, 50.0, bounds)
    photos = tmp_path / "photos"
    photos.mkdir()
    names = [f"view_{k:03d}.png" for k in range(6)]
    for name in names:
        iio.imwrite(photos / name, np.zeros((48, 64, 3), np.uint8))
    (tmp_path / "scene").mkdir()
    folders = capture_layouts.write_llff(tmp_path / "scene", names, photos, rows)
    assert folders == ["images", "images_2", "images_4", "images_8"]
    files = sorted((tmp_path / "scene" / "images").iterdir())
    raw = np.load(tmp_path / "scene" / "poses_bounds.npy")
    np.testing.assert_allclose(
        llff_reader._llff_poses(raw, tmp_path / "p", files), poses, atol=1e-12
    )
    assert llff_reader.capture_size(tmp_path / "scene") == (64, 48)
    split = llff_reader.load_llff(tmp_path / "scene", "train", factor=2, hold_every=3)
    assert split.focal == pytest.approx(25.0)


def test_true_poses_through_the_blender_writer_and_reader_are_the_identity(tmp_path):
    poses = np.stack(ORBIT[:10])
    photos = _fake_photos(tmp_path / "photos", 10)
    (tmp_path / "scene").mkdir()
    names = [p.name for p in photos]
    counts = capture_layouts.write_blender(
        tmp_path / "scene", names, photos[0].parent, poses, 32, 40.0, test_every=4
    )
    assert counts == {"train": 7, "test": 3, "val": 3}
    train = blender_reader.load_blender(tmp_path / "scene", "train")
    test = blender_reader.load_blender(tmp_path / "scene", "test")
    np.testing.assert_allclose(train.camera_to_worlds, poses[[1, 2, 3, 5, 6, 7, 9]], atol=1e-6)
    np.testing.assert_allclose(test.camera_to_worlds, poses[[0, 4, 8]], atol=1e-6)
    assert train.focal == pytest.approx(40.0, rel=1e-6)


def _fake_photos(folder, count):
    folder.mkdir()
    paths = []
    for k in range(count):
        paths.append(folder / f"view_{k:03d}.png")
        iio.imwrite(paths[-1], np.full((32, 32, 3), 10 * k, np.uint8))
    return paths


def test_normalize_360_undoes_a_similarity_of_an_orbit():
    # An orbit around (1, 2, 3), turned and scaled: back to 4 around the origin, up +z.
    poses = np.stack(ORBIT)
    angle = 0.7
    c, s = np.cos(angle), np.sin(angle)
    turn = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    moved = poses.copy()
    moved[:, :3, :3] = turn @ poses[:, :3, :3]
    moved[:, :3, 3] = 2.5 * poses[:, :3, 3] @ turn.T + [1.0, 2.0, 3.0]
    normalized, _ = capture_layouts.normalize_360(moved)
    assert np.linalg.norm(normalized[:, :3, 3], axis=-1).mean() == pytest.approx(4.0)
    rotation, centre, scale = capture_layouts.pose_errors(normalized, poses)
    # (degrees through arccos near 1: 1e-6 is its rounding)
    assert rotation.max() < 1e-4 and centre.max() < 1e-6 and scale == pytest.approx(1.0)
    up = normalized[:, :3, 1].mean(0)
    np.testing.assert_allclose(up / np.linalg.norm(up), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(capture_layouts.focus_point(normalized), 0.0, atol=1e-9)


def test_depth_bounds_are_llffs_percentiles_of_the_visible_points():
    pose = np.eye(4)  # At the origin, looking down -z.
    depths = np.arange(1.0, 1001.0)
    points = np.stack([np.zeros_like(depths), np.zeros_like(depths), -depths], axis=-1)
    visible = [np.arange(1000)]
    bounds = capture_layouts.depth_bounds(pose[None], points, visible)
    np.testing.assert_allclose(bounds[0], np.percentile(depths, [0.1, 99.9]))
    # Only the points an image sees count.
    bounds = capture_layouts.depth_bounds(pose[None], points, [np.arange(10, 20)])
    np.testing.assert_allclose(bounds[0], np.percentile(depths[10:20], [0.1, 99.9]))


def test_the_layout_follows_how_far_the_views_spread():
    assert capture_layouts.choose_layout(np.stack(ARC))[0] == "llff"
    layout, why = capture_layouts.choose_layout(np.stack(ORBIT))
    assert layout == "blender" and "360" in why


def test_frames_kept_are_the_sharpest_of_each_stretch():
    rng = np.random.default_rng(0)
    sharp = rng.uniform(0, 255, (32, 32))
    blurred = (sharp + np.roll(sharp, 1, 0) + np.roll(sharp, 1, 1) + np.roll(sharp, 1, (0, 1))) / 4
    assert capture.sharpness(sharp) > capture.sharpness(blurred)
    scores = [1, 5, 2, 9, 3, 4, 8, 1]
    assert capture.choose_frames(scores, 4) == [1, 3, 5, 6]
    assert capture.choose_frames(scores, 10) == list(range(8))


# --- Errors --------------------------------------------------------------------------


def _run(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "jaxnerf.capture", *args],
        capture_output=True, text=True, cwd=cwd, timeout=300,
    )  # fmt: skip


@pytest.mark.slow
def test_bad_inputs_are_one_message_naming_what_to_do(tmp_path):
    _need_pycolmap()
    photos = _fake_photos(tmp_path / "two", 2)[0].parent
    result = _run(f"--images={photos}", f"--out={tmp_path / 'o1'}", cwd=tmp_path)
    assert result.returncode == 2 and "holds 2 images" in result.stderr
    assert "Traceback" not in result.stderr
    (tmp_path / "video.mp4").write_text("not a video")
    result = _run(f"--video={tmp_path / 'video.mp4'}", f"--out={tmp_path / 'o2'}", cwd=tmp_path)
    assert result.returncode == 2 and "Cannot read the video" in result.stderr
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "thesis.tex").write_text("keep me")
    result = _run(f"--images={photos}", f"--out={busy}", cwd=tmp_path)
    assert result.returncode == 2 and "no capture of jaxnerf's" in result.stderr
    assert (busy / "thesis.tex").read_text() == "keep me"
    result = _run(f"--out={tmp_path / 'o3'}", cwd=tmp_path)
    assert result.returncode == 2 and "--images=FOLDER or --video=FILE" in result.stderr
    iphone = tmp_path / "iphone"
    iphone.mkdir()
    for k in range(4):
        (iphone / f"IMG_{k:04d}.HEIC").write_bytes(b"\0\0\0\x18ftypheic")
    result = _run(f"--images={iphone}", f"--out={tmp_path / 'o4'}", cwd=tmp_path)
    assert result.returncode == 2 and "holds 4 photos this cannot read" in result.stderr
    assert "convert them to JPEG" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_photos_that_share_no_features_say_how_many_registered(tmp_path):
    _need_pycolmap()
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(5):  # Unrelated noise images: nothing to match.
        iio.imwrite(folder / f"n{k}.png", rng.integers(0, 256, (96, 96, 3), dtype=np.uint8))
    with pytest.raises(DataError, match=r"registered \d of the 5 images .* more overlap"):
        capture.capture(tmp_path / "out", images=folder, log=QUIET)


def test_without_pycolmap_the_error_names_the_extra(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_pycolmap(name, *args, **kwargs):
        if name == "pycolmap":
            raise ImportError("No module named 'pycolmap'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pycolmap)
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[capture\]'"):
        sfm.import_pycolmap()
    photos = _fake_photos(tmp_path / "p", 4)[0].parent
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[capture\]'"):
        capture.capture(tmp_path / "out", images=photos, log=QUIET)
    assert not (tmp_path / "out").exists()  # Nothing written before the check.


@pytest.mark.slow
def test_check_prints_the_capture_report(orbit):
    root, _ = orbit
    result = subprocess.run(
        [sys.executable, "-m", "jaxnerf.check", f"--data_dir={root / 'scene'}"],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "capture: 32 of 32 images registered" in result.stdout
    assert "layout: blender (360" in result.stdout
    report = json.loads((root / "scene" / "capture.json").read_text())
    assert report["points"] > 500
    # A capture can be replaced by another one in its folder (but nothing else is).
    shutil.copytree(root / "scene", root / "scene_copy")
    capture.prepare_out(root / "scene_copy")
    assert not any((root / "scene_copy").iterdir())


def test_capture_check_reports_the_median_training_time_and_the_machine(tmp_path):
    from experiments import capture_check

    machine = {"cpu_model": "Some CPU", "cpu_cores": 2, "jax": "0.0.1"}
    for k, scene in enumerate(capture_check.SCENES):
        run = tmp_path / "runs" / f"{scene}_seed0"
        (run / "eval_test_800").mkdir(parents=True)
        metrics = {"psnr": 20.0 + k, "ssim": 0.5, "machine": machine}
        (run / "eval_test_800" / "metrics.json").write_text(json.dumps(metrics))
        # The newest attempt_seconds counts; a torn line and rows without one do not.
        rows = [{"step": 400, "attempt_seconds": 5.0}, {"step": 800, "val_psnr": 19.0},
                {"step": 800, "attempt_seconds": 10.0 * (k + 1)}]  # fmt: skip
        text = "".join(json.dumps(row) + "\n" for row in rows)
        (run / "metrics.jsonl").write_text(text + '{"step": 8')
    results = capture_check.train_all(tmp_path, [0])
    assert [m["train_seconds"] for m in results["true"]] == [20.0]
    line = capture_check.timing_line(results)
    assert "20 s a run (median of 3" in line and "Some CPU, 2 cores, jax 0.0.1" in line
    (tmp_path / "runs" / "true_seed0" / "metrics.jsonl").unlink()
    assert capture_check.train_all(tmp_path, [0])["true"][0]["train_seconds"] is None
