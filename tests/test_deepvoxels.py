"""The DeepVoxels reader end to end: the built-in scene written in the DeepVoxels layout
reads as its Blender-format twin; the pose convention, focal scaling and near/far rule in
closed form; the config takes its unset --near/--far from the reader."""

import os
import shutil
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf import config_flags
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, DataError
from jaxnerf.scenes import blender_reader, builtin, datasets, deepvoxels_reader, reading

SIZE = 8
COUNTS = {"num_train": 3, "num_val": 2, "num_test": 9}


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """The same scene in the DeepVoxels and the Blender layout."""
    root = tmp_path_factory.mktemp("twins")
    return (
        builtin.write_deepvoxels_scene(root / "dv", image_size=SIZE, **COUNTS),
        builtin.write_builtin_scene(root / "blender", image_size=SIZE, **COUNTS),
    )


@pytest.fixture()
def dv_dir(twins, tmp_path):
    """A copy of the DeepVoxels twin that a test may break."""
    return shutil.copytree(twins[0], tmp_path / "dv")


def test_written_scene_reads_as_its_blender_twin(twins):
    dv_dir, blender_dir = twins
    for split in reading.SPLITS:
        dv = deepvoxels_reader.load_deepvoxels(dv_dir, split)
        blender = blender_reader.load_blender(blender_dir, split)
        # Val and test keep every 8th view, as the NeRF code: 2 -> [0], 9 -> [0, 8].
        index = {"train": [0, 1, 2], "val": [0], "test": [0, 8]}[split]
        assert [os.path.basename(n) for n in dv.names] == [f"{i:06d}.png" for i in index]
        np.testing.assert_allclose(
            dv.camera_to_worlds, blender.camera_to_worlds[index], rtol=0, atol=1e-6
        )
        # The DeepVoxels twin stores RGB already on white, rounded to 8 bits once more.
        np.testing.assert_allclose(dv.images, blender.images[index], rtol=0, atol=0.5 / 255 + 1e-6)
        assert dv.focal == pytest.approx(blender.focal, rel=1e-9)
        assert dv.channels == 3 and dv.alpha is None
        assert datasets.count_images(Config(dataset="deepvoxels", data_dir=str(dv_dir)), split) == (
            len(index)
        )


def test_near_far_are_the_mean_camera_distance_minus_and_plus_one(twins, tmp_path):
    dv_dir = twins[0]
    # Every built-in camera is CAMERA_RADIUS from the origin.
    radius = builtin.CAMERA_RADIUS
    assert deepvoxels_reader.deepvoxels_bounds(dv_dir) == pytest.approx((radius - 1, radius + 1))
    read_bounds = datasets.bounds_reader_of("deepvoxels")
    assert read_bounds(str(dv_dir)) == pytest.approx({"near": radius - 1, "far": radius + 1})
    assert [datasets.bounds_reader_of(name) for name in ("blender", "llff")] == [None, None]
    # The config takes the bounds the user left unset from the scene, and keeps a given one.
    given_far = Config(dataset="deepvoxels", data_dir=str(dv_dir), far=9.0)
    config = config_flags.with_default_bounds(given_far, {"far"}, datasets.bounds_reader_of)
    assert (config.near, config.far) == (pytest.approx(radius - 1), 9.0)
    for split in reading.SPLITS:
        bounds = deepvoxels_reader.load_deepvoxels(dv_dir, split).bounds
        np.testing.assert_allclose(bounds, [[radius - 1, radius + 1]] * len(bounds), rtol=1e-6)
    with pytest.raises(ConfigError, match="--dataset=deepvoxels needs --data_dir"):
        read_bounds("")
    # Cameras within the unit ball: the rule would give a negative near bound.
    close = shutil.copytree(dv_dir, tmp_path / "close")
    for path in (close / "train" / "pose").iterdir():
        matrix = np.loadtxt(path)
        matrix[:3, 3] /= 8.0
        np.savetxt(path, matrix)
    with pytest.raises(DataError, match="lie 0.5 from the origin on average.*--near and --far"):
        read_bounds(str(close))


def _camera_at_minus_y(world_to_camera=False):
    """An OpenCV-axes camera at (0, -5, 0) looking at the origin, image down = world -z."""
    camera_to_world = np.array(
        [[1.0, 0, 0, 0], [0, 0, 1, -5], [0, -1, 0, 0], [0, 0, 0, 1]]
    )  # Columns: right +x, down -z, forward +y, position.
    return np.linalg.inv(camera_to_world) if world_to_camera else camera_to_world


@pytest.mark.parametrize("world_to_camera", [False, True])
def test_poses_become_opengl_camera_to_world(dv_dir, world_to_camera):
    np.savetxt(dv_dir / "train" / "pose" / "000001.txt", _camera_at_minus_y(world_to_camera))
    if world_to_camera:
        intrinsics = dv_dir / "train" / "intrinsics.txt"
        intrinsics.write_text(intrinsics.read_text() + "1\n")
        for i in (0, 2):  # The other poses must then be world-to-camera too.
            path = dv_dir / "train" / "pose" / f"{i:06d}.txt"
            np.savetxt(path, np.linalg.inv(np.loadtxt(path)))
    pose = deepvoxels_reader.load_deepvoxels(dv_dir, "train").camera_to_worlds[1]
    # OpenGL: the camera looks down its -z axis, +y up.
    np.testing.assert_allclose(-pose[:3, 2], [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(pose[:3, 1], [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(pose[:3, 3], [0, -5, 0], atol=1e-6)


def test_focal_scales_with_the_image_size_and_factor(dv_dir):
    full = deepvoxels_reader.load_deepvoxels(dv_dir, "train")
    half = deepvoxels_reader.load_deepvoxels(dv_dir, "train", factor=2)
    assert half.focal == pytest.approx(full.focal / 2, rel=1e-9)
    np.testing.assert_allclose(
        half.images, full.images.reshape(3, 4, 2, 4, 2, 3).mean(axis=(2, 4)), atol=1e-6
    )
    # The intrinsics given for 16x16 images: f is in pixels of that size.
    intrinsics = dv_dir / "train" / "intrinsics.txt"
    f = intrinsics.read_text().split()[0]
    lines = f"{2 * float(f)!r} 8. 8. 0.\n0. 0. 0.\n0.\n1.\n16 16\n"
    intrinsics.write_text(lines)
    focal = deepvoxels_reader.load_deepvoxels(dv_dir, "train").focal
    assert focal == pytest.approx(full.focal, rel=1e-9)


def test_rgba_images_are_composited_and_not_mixed_with_rgb(dv_dir):
    rng = np.random.default_rng(0)
    rgba = rng.integers(0, 256, (3, SIZE, SIZE, 4), dtype=np.uint8)
    iio.imwrite(dv_dir / "train" / "rgb" / "000001.png", rgba[1])
    with pytest.raises(DataError, match="000001.png is RGBA but .*000000.png is RGB"):
        deepvoxels_reader.load_deepvoxels(dv_dir, "train")
    for i in (0, 2):
        iio.imwrite(dv_dir / "train" / "rgb" / f"{i:06d}.png", rgba[i])
    unit = rgba / 255.0
    for white in (True, False):
        split = deepvoxels_reader.load_deepvoxels(dv_dir, "train", white_background=white)
        expected = unit[..., :3] * unit[..., 3:] + (1 - unit[..., 3:] if white else 0)
        np.testing.assert_allclose(split.images, expected, atol=1e-6)
        np.testing.assert_allclose(split.alpha, unit[..., 3], atol=1e-6)


def test_the_downloads_nested_layout_is_named(tmp_path, twins):
    # The DeepVoxels download: <root>/<split>/<scene>/.
    for split in ("train", "validation", "test"):
        (tmp_path / "synthetic_scenes" / split).mkdir(parents=True)
        shutil.copytree(twins[0] / split, tmp_path / "synthetic_scenes" / split / "cube")
    with pytest.raises(DataError, match=r"holds the scenes \['cube'\].*<root>/<split>/<scene>/"):
        deepvoxels_reader.load_deepvoxels(tmp_path / "synthetic_scenes", "train")


@pytest.mark.slow
def test_check_cli_takes_near_far_from_the_cameras(twins, tmp_path):
    """jaxnerf.check builds its config from flags as jaxnerf.train does."""
    result = subprocess.run(
        [sys.executable, "-m", "jaxnerf.check", "--dataset=deepvoxels",
         f"--data_dir={twins[0]}", "--num_train_images=2"],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "(deepvoxels, --factor=1) is valid." in result.stdout
    lines = result.stdout.splitlines()
    assert any(line.split()[:2] == ["train", "2"] for line in lines), result.stdout
    assert "near/far: 3 / 5 (--near, --far)" in result.stdout
    assert "warning" not in result.stdout
