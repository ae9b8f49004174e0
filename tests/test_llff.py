import dataclasses
import shutil

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf.errors import DataError
from jaxnerf.export import camera_paths
from jaxnerf.nerf import rays
from jaxnerf.runs import evaluation
from jaxnerf.scenes import camera_poses, datasets, llff_reader

from .test_evaluation import _check_against_pngs

FERN_FOCAL = 3260.52633288 / 8


def _ray(origin, direction):
    o = jnp.asarray([origin], jnp.float32)
    d = jnp.asarray([direction], jnp.float32)
    return rays.Rays(o, d, rays.unit_vectors(d))


def test_ndc_centre_ray_is_the_z_axis_from_minus_one_to_one():
    ndc = rays.ndc_rays(_ray([0, 0, 0], [0, 0, -1]), 40, 60, 50.0)
    np.testing.assert_allclose(ndc.origins[0], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(ndc.directions[0], [0, 0, 2], atol=1e-6)  # t = 1 is z = +1.
    np.testing.assert_allclose(ndc.viewdirs[0], [0, 0, -1])


def test_ndc_maps_a_known_point_to_its_closed_form():
    height, width, focal, near = 40, 60, 50.0, 1.0
    origin = np.array([0.3, -0.2, 0.5])
    point = np.array([1.0, 0.7, -6.0])
    ndc = rays.ndc_rays(_ray(origin, (point - origin) / 2.0), height, width, focal, near)
    expected = np.array(
        [
            -2 * focal / width * point[0] / point[2],
            -2 * focal / height * point[1] / point[2],
            1 + 2 * near / point[2],
        ]
    )
    o, d = np.asarray(ndc.origins[0]), np.asarray(ndc.directions[0])
    t = (expected[2] - o[2]) / d[2]
    np.testing.assert_allclose(o + t * d, expected, atol=1e-5)
    assert 0 < t < 1
    # The origin moved to the near plane: NDC z = -1 there.
    assert o[2] == pytest.approx(-1.0, abs=1e-6)


def test_fern_reader(fern_dir):
    train = llff_reader.load_llff(fern_dir, "train", factor=8)
    test = llff_reader.load_llff(fern_dir, "test", factor=8)
    assert train.images.shape == (17, 378, 504, 3) and test.images.shape == (3, 378, 504, 3)
    assert [n.rsplit("/", 1)[-1] for n in test.names] == [
        "image000.png",
        "image008.png",
        "image016.png",
    ]
    assert train.focal == pytest.approx(FERN_FOCAL, rel=1e-6)
    poses = np.concatenate([train.camera_to_worlds, test.camera_to_worlds]).astype(np.float64)
    rotations = poses[:, :3, :3]
    gram = rotations @ rotations.transpose(0, 2, 1)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-5)
    np.testing.assert_allclose(camera_poses.average_pose(poses), np.eye(4), atol=1e-5)
    bounds = np.concatenate([train.bounds, test.bounds])
    assert bounds.min() == pytest.approx(1 / 0.75, rel=1e-5)
    # Forward-facing: every camera looks roughly down the average -z.
    assert np.all(poses[:, 2, 2] > 0.9)


def test_fern_mismatched_count_and_bad_poses(fern_dir, tmp_path):
    scene = tmp_path / "fern"
    shutil.copytree(fern_dir, scene)
    (scene / "images_8" / "image019.png").unlink()
    with pytest.raises(DataError, match="19 images but .* 20 poses"):
        llff_reader.load_llff(scene, "train", factor=8)
    poses = scene / "poses_bounds.npy"
    data = poses.read_bytes()
    poses.write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="poses_bounds.npy"):
        llff_reader.load_llff(scene, "train", factor=8)
    poses.write_bytes(data)
    with pytest.raises(DataError, match="images_4"):
        llff_reader.load_llff(scene, "train", factor=4)
    np.save(poses, np.zeros((20, 15)))
    with pytest.raises(DataError, match=r"shape \(20, 15\)"):
        llff_reader.load_llff(scene, "train", factor=8)


def _assert_rotations(poses):
    rotations = poses[:, :3, :3]
    gram = rotations @ rotations.transpose(0, 2, 1)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-6)


def test_spiral_path(fern_dir):
    train = llff_reader.load_llff(fern_dir, "train", factor=8)
    poses = train.camera_to_worlds.astype(np.float64)
    path = camera_paths.spiral_path(poses, train.bounds, num_frames=30)
    assert path.shape == (30, 4, 4)
    _assert_rotations(path)
    # The spiral stays within the spread of the captured cameras, facing forward.
    centre = camera_poses.average_pose(poses)[:3, 3]
    spread = np.abs(poses[:, :3, 3] - centre).max(0)
    assert np.all(np.abs(path[:, :3, 3] - centre) <= spread + 1e-6)
    assert np.all(path[:, 2, 2] > 0.9)


def test_orbit_path_has_constant_elevation_and_distance():
    poses = camera_paths.orbit_path(
        camera_poses.look_frame(np.array([3.0, 1, 2]), np.array([0, 0, 1.0]), [3, 1, 2])[None],
        num_frames=12,
    )
    assert poses.shape == (12, 4, 4)
    _assert_rotations(poses)
    positions = poses[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(positions, axis=-1), np.sqrt(14), rtol=1e-6)
    np.testing.assert_allclose(positions[:, 2], 2.0, atol=1e-6)
    # Each camera looks at the origin: its -z axis points back to it.
    np.testing.assert_allclose(poses[:, :3, 2], positions / np.sqrt(14), atol=1e-6)
    azimuths = np.unwrap(np.arctan2(positions[:, 1], positions[:, 0]))
    np.testing.assert_allclose(np.abs(np.diff(azimuths)), 2 * np.pi / 12, atol=1e-6)


def test_spherify_centres_cameras_on_unit_sphere(fern_dir):
    splits = [
        llff_reader.load_llff(fern_dir, s, factor=8, spherify=True) for s in ("train", "test")
    ]
    poses = np.concatenate([s.camera_to_worlds for s in splits])
    radii = np.linalg.norm(poses[:, :3, 3], axis=-1)
    assert np.sqrt(np.mean(radii**2)) == pytest.approx(1.0, rel=1e-4)
    _assert_rotations(poses.astype(np.float64))


def test_llff_config_uses_ndc():
    from jaxnerf.config import Config

    assert Config(dataset="llff").use_ndc
    assert not Config(dataset="llff", spherify=True).use_ndc
    assert not dataclasses.replace(Config(), ndc=True).use_ndc  # Blender: never.


@pytest.mark.slow
def test_llff_trains_and_renders_a_spiral(fern_dir, tiny_config, tmp_path):
    from jaxnerf import render
    from jaxnerf import train as train_lib

    cfg = dataclasses.replace(
        tiny_config,
        dataset="llff",
        data_dir=str(fern_dir),
        factor=8,
        near=0.0,
        far=1.0,
        white_background=False,
        max_steps=2,
        chunk=8192,
        train_dir=str(tmp_path),
    )
    state = train_lib.train(cfg)
    out = render.render_path(cfg, state.model, 2, num_frames=2, downscale=3)
    assert out.name == "render_spiral_2"
    assert (out / "rgb.gif").is_file() and (out / "depth_001.png").is_file()
    assert iio.imread(out / "rgb_000.png").shape[:2] == (378 // 3, 504 // 3)
    # The held-out views' metrics, recomputed from the written PNGs against the files:
    # LLFF holds out every 8th image (--llff_hold=8), in file-name order: the first is
    # image000 (the hold-out order is tested on a generated scene in test_datasets.py;
    # one 504x378 view keeps this test short).
    evaluation.evaluate(cfg, state.model, 2, "test", max_images=1)
    files = sorted(p for p in (fern_dir / "images_8").iterdir() if p.suffix.lower() == ".png")
    truths = [iio.imread(p)[..., :3].astype(np.float64) / 255.0 for p in files[:1]]
    _check_against_pngs(tmp_path / "eval_test_2", truths)


def test_downscaled_render_rays_subsample_the_full_size_rays():
    # Scaling the focal with the image keeps the field of view: with rays through
    # pixel corners, the rays of a half-size frame are every other full-size ray.
    from jaxnerf.config import Config

    cfg = Config(dataset="llff", near=0.0, far=1.0)
    pose = np.eye(4)[:3]
    pose[:, 3] = [0.1, -0.2, 0.3]
    full = datasets.camera_rays(24, 32, 30.0, pose, cfg)
    half = datasets.camera_rays(12, 16, 15.0, pose, cfg)
    for a, b in zip(half, full, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[::2, ::2], atol=1e-6)
