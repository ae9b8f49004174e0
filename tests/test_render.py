"""jaxnerf.render: its frames are render_image of the path's poses, its GIFs hold those
frames, the command runs, and 360-degree scenes orbit the origin."""

import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from jaxnerf import render
from jaxnerf.config import Config
from jaxnerf.errors import OutputError
from jaxnerf.export.images import depth_colors, to_uint8
from jaxnerf.nerf import model
from jaxnerf.scenes import camera_poses, datasets, reading

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_frames_are_render_image_of_the_path_and_gifs_hold_them(tiny_run):
    cfg, state = tiny_run
    out = render.render_path(cfg, state.model, 2, num_frames=3, fps=5)
    _, poses = render.path_poses(cfg, datasets.load_split(cfg, "train"), 3)
    split = datasets.load_split(cfg, "train")
    gif_rgb, gif_depth = iio.imread(out / "rgb.gif"), iio.imread(out / "depth.gif")
    assert gif_rgb.shape[0] == gif_depth.shape[0] == 3
    for i, pose in enumerate(poses):
        rays = datasets.camera_rays(split.height, split.width, split.focal, pose, cfg)
        image = model.render_image(state.model, rays, cfg, cfg.chunk)
        assert np.array_equal(iio.imread(out / f"rgb_{i:03d}.png"), to_uint8(image["rgb"]))
        depth = to_uint8(depth_colors(image["depth"], image["acc"], cfg.near, cfg.far))
        assert np.array_equal(iio.imread(out / f"depth_{i:03d}.png"), depth)
        assert np.array_equal(iio.imread(out / f"acc_{i:03d}.png"), to_uint8(image["acc"]))
        # GIF frames are palette-quantized copies of the PNG frames.
        for gif, png in ((gif_rgb[i], image["rgb"]), (gif_depth[i], depth / 255.0)):
            assert np.abs(gif[..., :3] / 255.0 - np.clip(png, 0, 1)).mean() < 0.03


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # reading MP4s starts ffmpeg
def test_mp4s_hold_the_frames_and_a_failed_write_is_an_error_naming_the_file(tiny_run, monkeypatch):
    cfg, state = tiny_run
    assert render.ffmpeg_available()  # The test extra installs imageio[ffmpeg].
    out = render.render_path(cfg, state.model, 2, num_frames=3, fps=5)
    assert len(list(iio.imiter(out / "rgb.mp4", plugin="FFMPEG"))) == 3
    # Odd sides (the half-size fern's 189 rows) give video frames one edge row larger,
    # not resized ones.
    odd = np.arange(2 * 5 * 7 * 3, dtype=np.uint8).reshape(2, 5, 7, 3)
    even = render.even_sided(odd)
    assert even.shape == (2, 6, 8, 3)
    np.testing.assert_array_equal(even[:, :5, :7], odd)
    np.testing.assert_array_equal(even[:, 5, :7], odd[:, 4])
    real_imwrite = iio.imwrite

    def full_disk(path, *args, **kwargs):
        if str(path).endswith(".mp4"):
            raise OSError(28, "No space left on device")
        return real_imwrite(path, *args, **kwargs)

    monkeypatch.setattr(render.iio, "imwrite", full_disk)
    with pytest.raises(OutputError, match=r"rgb\.mp4 failed .*No space left"):
        render.render_path(cfg, state.model, 2, num_frames=3, fps=5)
    # Without the plugin the MP4s are passed over, and the GIFs still written.
    monkeypatch.setattr(render, "ffmpeg_available", lambda: False)
    (out / "rgb.gif").unlink()
    render.render_path(cfg, state.model, 2, num_frames=3, fps=5)
    assert (out / "rgb.gif").is_file()


@pytest.mark.slow
def test_render_command_runs_and_refuses_bad_flags(tiny_run, tmp_path):
    cfg, _ = tiny_run
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=REPO_ROOT)
    command = [sys.executable, "-m", "jaxnerf.render", f"--train_dir={cfg.train_dir}"]
    done = subprocess.run(
        [*command, "--num_frames=2", "--fps=4"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    out = os.path.join(cfg.train_dir, "render_orbit_2")
    assert iio.imread(os.path.join(out, "rgb.gif")).shape[:3] == (2, 16, 16)
    assert f"wrote 2 frames, GIFs and MP4s to {out}" in done.stdout
    bad = subprocess.run(
        [*command, "--num_frames=0"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    assert bad.returncode == 2 and "--num_frames" in bad.stderr and "Traceback" not in bad.stderr


def _cameras_on_a_circle(radius, elevation_deg, count):
    up = np.array([0.0, 0.0, 1.0])
    poses = []
    for azimuth in np.linspace(0, 2 * np.pi, count, endpoint=False):
        e = np.deg2rad(elevation_deg)
        position = radius * np.array(
            [np.cos(e) * np.cos(azimuth), np.cos(e) * np.sin(azimuth), np.sin(e)]
        )
        poses.append(camera_poses.look_frame(position, up, position))
    return np.stack(poses)


@pytest.mark.parametrize("dataset, spherify", [("blender", False), ("llff", True)])
def test_360_scenes_orbit_the_origin_at_the_cameras_distance_and_elevation(dataset, spherify):
    poses = _cameras_on_a_circle(radius=3.0, elevation_deg=25.0, count=7)
    split = reading.SceneSplit(
        images=np.zeros((7, 2, 2, 3), np.float32),
        camera_to_worlds=poses.astype(np.float32),
        focal=2.0,
        names=tuple(map(str, range(7))),
        channels=3,
    )
    name, path = render.path_poses(Config(dataset=dataset, spherify=spherify), split, 12)
    assert name == "orbit" and path.shape == (12, 4, 4)
    centres = path[:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(centres, axis=-1), 3.0, rtol=1e-5)
    elevations = np.rad2deg(np.arcsin(centres[:, 2] / np.linalg.norm(centres, axis=-1)))
    np.testing.assert_allclose(elevations, 25.0, atol=1e-4)
    # Each camera looks down its -z axis, at the origin; a full turn of azimuths.
    looking = -path[:, :3, 2]
    np.testing.assert_allclose(looking, -centres / 3.0, atol=1e-5)
    azimuths = np.sort(np.mod(np.arctan2(centres[:, 1], centres[:, 0]), 2 * np.pi))
    np.testing.assert_allclose(np.diff(azimuths), 2 * np.pi / 12, atol=1e-5)
