import json
import math
import shutil

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf import datasets, scene
from jaxnerf.config import Config
from jaxnerf.errors import DataError

LEGO_FOCAL = 0.5 * 200 / math.tan(0.5 * 0.6911112070083618)


def test_lego_counts_shapes_focal(lego_dir):
    train = datasets.load_blender(lego_dir, "train")
    assert train.images.shape == (100, 200, 200, 3) and train.images.dtype == np.float32
    assert train.camera_to_worlds.shape == (100, 4, 4)
    assert train.focal == pytest.approx(LEGO_FOCAL, rel=1e-6)
    # Corners of lego frames are empty: white after compositing.
    np.testing.assert_allclose(train.images[:, 0, 0], 1.0, atol=1e-6)
    assert 0.1 < train.images.mean() < 0.95
    test = datasets.load_blender(lego_dir, "test", factor=2, white_background=False)
    assert test.images.shape == (200, 100, 100, 3)
    assert test.focal == pytest.approx(LEGO_FOCAL / 2, rel=1e-6)
    np.testing.assert_allclose(test.images[:, 0, 0], 0.0, atol=1e-6)


def test_downsample_is_area_average():
    images = np.arange(2 * 4 * 6 * 1, dtype=np.float32).reshape(2, 4, 6, 1)
    small = datasets.downsample(images, 2)
    assert small.shape == (2, 2, 3, 1)
    assert small[0, 0, 0, 0] == pytest.approx(np.mean(images[0, :2, :2, 0]))
    assert small[1, 1, 2, 0] == pytest.approx(np.mean(images[1, 2:, 4:, 0]))


def test_split_rays_match_image_layout():
    split = datasets.SceneSplit(
        images=np.random.default_rng(0).random((2, 3, 4, 3)).astype(np.float32),
        camera_to_worlds=np.stack([np.eye(4), np.eye(4)]).astype(np.float32),
        focal=2.0,
        names=("a", "b"),
    )
    rays, pixels = datasets.split_rays(split, Config())
    assert rays.origins.shape == (24, 3)
    np.testing.assert_array_equal(pixels[13], split.images[1, 0, 1])


@pytest.fixture()
def scene_dir(tmp_path):
    return scene.write_builtin_scene(
        tmp_path / "s", image_size=8, num_train=3, num_val=1, num_test=1
    )


def _edit_json(path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def _expect(match, *args, **kwargs):
    with pytest.raises(DataError, match=match):
        datasets.load_blender(*args, **kwargs)


def test_missing_folder_and_file(tmp_path, scene_dir):
    _expect("does not exist", tmp_path / "nope", "train")
    (tmp_path / "f").write_text("x")
    _expect("is a file", tmp_path / "f", "train")
    (scene_dir / "transforms_val.json").unlink()
    _expect("transforms_val.json", scene_dir, "val")


def test_malformed_and_incomplete_json(scene_dir):
    path = scene_dir / "transforms_train.json"
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    _expect("not valid JSON", scene_dir, "train")
    path.write_text(text)
    _edit_json(path, lambda m: m.pop("camera_angle_x"))
    _expect("camera_angle_x", scene_dir, "train")
    path.write_text(text)
    _edit_json(path, lambda m: m["frames"][1].pop("transform_matrix"))
    _expect("frame 1", scene_dir, "train")
    path.write_text(text)
    _edit_json(path, lambda m: m.update(frames=[]))
    _expect("frames", scene_dir, "train")
    path.write_text(text)
    _edit_json(path, lambda m: m["frames"][0].update(transform_matrix=[[1, 0], [0, 1]]))
    _expect("4x4", scene_dir, "train")


def test_missing_unreadable_and_mismatched_images(scene_dir):
    image = scene_dir / "train" / "r_1.png"
    data = image.read_bytes()
    image.unlink()
    _expect("Missing image.*r_1.png", scene_dir, "train")
    image.write_bytes(data[:20])
    _expect("Cannot read image.*r_1.png", scene_dir, "train")
    iio.imwrite(image, np.zeros((16, 8, 4), np.uint8))
    _expect("r_1.png is 8x16.*one size", scene_dir, "train")
    shutil.copy(scene_dir / "train" / "r_0.png", image)
    _expect("--factor=3", scene_dir, "train", factor=3)
    assert datasets.load_blender(scene_dir, "train").images.shape == (3, 8, 8, 3)
