"""The scenes made from other scenes (experiments/photo_backdrop_scene.py: an RGBA
object in front of a photo-papered sphere; experiments/thinned_scene.py: fewer
evenly spaced views), and the backdrop's texture lookup (ray_tracer)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from experiments import photo_backdrop_scene, thinned_scene
from jaxnerf.scenes import blender_reader, builtin, ray_tracer, reading

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def object_scene(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    # The built-in objects on a transparent background: an RGBA scene, as lego is.
    out = tmp_path_factory.mktemp("object") / "scene"
    return builtin.write_builtin_scene(out, image_size=12, num_train=3, num_val=2, num_test=7)


def _photo() -> np.ndarray:
    rows, cols = np.meshgrid(np.linspace(0, 1, 5), np.linspace(0, 1, 7), indexing="ij")
    return np.stack([rows, cols, 0.5 * np.ones_like(rows)], -1)  # [5, 7, 3], all distinct


def test_mirrored_repeat_folds_every_coordinate_into_the_unit_interval():
    u = np.asarray([0.0, 0.25, 1.0, 1.25, 2.0, 2.25, -0.25, 3.5])
    np.testing.assert_allclose(
        ray_tracer.mirrored_repeat(u), [0, 0.25, 1, 0.75, 0, 0.25, 0.25, 0.5]
    )


def test_the_photo_backdrop_is_read_where_the_rays_leave_its_sphere():
    photo, radius = _photo(), 10.0
    # +x: longitude 0 (half way round: u = 2, folded to 0), latitude 0 (v = 1): the last
    # row's first pixel. Straight up and straight down: the first row (v = 0 and 2).
    # The same exit point from another origin gives the same colour.
    origins = np.asarray([[0, 0, 0], [0, 0, 0], [0, 0, 0], [3.0, 0, 0]], np.float64)
    directions = np.asarray([[1, 0, 0], [0, 0, 1], [0, 0, -1], [1, 0, 0]], np.float64)
    colours = ray_tracer.photo_backdrop_color(origins, directions, photo, radius)
    np.testing.assert_allclose(colours[0], photo[-1, 0], atol=1e-9)
    # At the poles longitude is atan2(0, 0) = 0: the first column.
    np.testing.assert_allclose(colours[1], photo[0, 0], atol=1e-9)
    np.testing.assert_allclose(colours[2], photo[0, 0], atol=1e-9)
    # 45 degrees round from +x and 30 up: u = (pi/4 + pi) / (2 pi) * 4 = 2.5 (folded: 0.5,
    # the middle column), v = (pi/2 - pi/6) / pi * 2 = 2/3.
    up = np.asarray([[np.cos(np.pi / 6) / np.sqrt(2), np.cos(np.pi / 6) / np.sqrt(2), 0.5]])
    colour = ray_tracer.photo_backdrop_color(np.zeros((1, 3)), up, photo, radius)
    np.testing.assert_allclose(colour[0, :2], [2 / 3, 0.5], atol=1e-9)
    np.testing.assert_allclose(colours[3], colours[0], atol=1e-9)
    # Between pixels: bilinear, the mean of the four around a point half way.
    half = ray_tracer.bilinear_lookup(photo, np.asarray([1.5]), np.asarray([2.5]))
    np.testing.assert_allclose(half[0], photo[1:3, 2:4].mean(axis=(0, 1)), atol=1e-12)


def test_the_photo_backdrop_scene_composites_the_object_by_its_alpha(object_scene, tmp_path):
    photo = _photo()
    out = tmp_path / "composite"
    result = photo_backdrop_scene.write_scene(
        object_scene, photo, out, 0.0, {"val": 0, "test": 3}, supersample=1
    )
    assert result["views"] == {"train": 3, "val": 2, "test": 3}
    poses = [
        f["transform_matrix"]
        for f in json.loads((object_scene / "transforms_train.json").read_text())["frames"]
    ]
    assert result["radius"] == pytest.approx(
        3 * np.mean([np.linalg.norm(np.asarray(p)[:3, 3]) for p in poses])
    )
    source = blender_reader.load_blender(object_scene, "test", white_background=False)
    written = blender_reader.load_blender(out, "test", white_background=False)
    kept = reading.evenly_spaced(7, 3)
    np.testing.assert_array_equal(written.camera_to_worlds, source.camera_to_worlds[kept])
    assert written.channels == 3  # Opaque RGB: the backdrop fills every pixel.
    for n, index in enumerate(kept):
        backdrop = photo_backdrop_scene.backdrop_image(
            np.asarray(source.camera_to_worlds[index], np.float64), 12, 12, source.focal,
            photo, result["radius"], 1,
        )  # fmt: skip
        alpha = source.alpha[index][..., None]
        expected = source.images[index] + (1 - alpha) * backdrop
        np.testing.assert_allclose(written.images[n], expected, atol=0.5 / 255 + 1e-6)
        assert np.any(alpha == 0) and np.any(alpha == 1)  # Both kinds of pixel are checked.


def test_the_photo_backdrop_app_refuses_an_opaque_object_scene(object_scene, tmp_path):
    opaque = photo_backdrop_scene.write_scene(
        object_scene, _photo(), tmp_path / "opaque", 0.0, {}, 1
    )
    assert opaque["views"]["test"] == 7
    iio.imwrite(tmp_path / "photo.png", (255 * _photo()).astype(np.uint8))
    command = [sys.executable, "-m", "experiments.photo_backdrop_scene",
               f"--object={tmp_path / 'opaque'}", f"--photo={tmp_path / 'photo.png'}",
               f"--out={tmp_path / 'again'}"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
    assert done.returncode != 0 and "no transparent pixels" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_thinned_scene_keeps_evenly_spaced_views_linked_to_their_images(object_scene, tmp_path):
    out = tmp_path / "thin"
    kept = thinned_scene.thin_scene(object_scene, out, {"val": 0, "test": 3})
    assert kept == {"train": 3, "val": 2, "test": 3}
    source = blender_reader.load_blender(object_scene, "test")
    thin = blender_reader.load_blender(out, "test")
    index = reading.evenly_spaced(7, 3)
    assert index.tolist() == [0, 3, 6]
    np.testing.assert_array_equal(thin.images, source.images[index])
    np.testing.assert_array_equal(thin.camera_to_worlds, source.camera_to_worlds[index])
    np.testing.assert_array_equal(thin.alpha, source.alpha[index])
    assert (out / "test" / "r_1.png").is_symlink()
