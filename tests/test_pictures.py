"""The docs' picture scripts: what they compose and the record they leave beside it."""

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from experiments import spiral_picture, views_picture
from jaxnerf.errors import ConfigError


def _flat(height, width, colour):
    return np.broadcast_to(np.asarray(colour, np.uint8), (height, width, 3)).copy()


def test_views_picture_rows_are_truth_render_depth():
    truth, render, depth = _flat(4, 5, (10, 0, 0)), _flat(4, 5, (0, 20, 0)), _flat(4, 5, (0, 0, 30))
    image = views_picture.picture([truth, truth], [render, render], [depth, depth])
    assert image.shape == (4 + 2 + 4, 3 * 5 + 2 * 2, 3)
    np.testing.assert_array_equal(image[:4, 7:12], render)
    np.testing.assert_array_equal(image[4:6], 255)  # the white spacer between rows


def test_side_by_side_puts_depth_right_of_rgb():
    rgb, depth = _flat(3, 4, (1, 2, 3)), np.zeros((3, 4, 4), np.uint8)  # depth with alpha
    image = spiral_picture.side_by_side(rgb, depth)
    assert image.shape == (3, 10, 3)
    np.testing.assert_array_equal(image[:, :4], rgb)
    np.testing.assert_array_equal(image[:, 4:6], 255)
    np.testing.assert_array_equal(image[:, 6:], 0)


def _render_folder(run_dir, name, colours):
    folder = run_dir / name
    folder.mkdir(parents=True)
    for index, colour in enumerate(colours):
        iio.imwrite(folder / f"rgb_{index:03d}.png", _flat(6, 8, colour))
        iio.imwrite(folder / f"depth_{index:03d}.png", _flat(6, 8, (0, 0, 255)))
    return folder


def test_newest_render_takes_the_highest_step(tmp_path):
    _render_folder(tmp_path, "render_spiral_900", [(255, 0, 0)])
    newest = _render_folder(tmp_path, "render_orbit_1200", [(0, 255, 0)])
    (tmp_path / "render_spiral_5000").mkdir()  # no frames: not a render
    assert spiral_picture.newest_render(tmp_path) == (newest, "orbit", 1200)


def test_newest_render_without_one_says_what_to_run(tmp_path):
    with pytest.raises(ConfigError, match="jaxnerf.render"):
        spiral_picture.newest_render(tmp_path)


def test_spiral_picture_writes_every_nth_frame_and_its_record(tmp_path):
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 0), (255, 255, 255), (255, 0, 255)]
    _render_folder(tmp_path / "run", "render_spiral_300", colours)
    eval_dir = tmp_path / "run" / "eval_test_300"
    eval_dir.mkdir()
    (eval_dir / "metrics.json").write_text(
        json.dumps({"psnr": 21.5, "ssim": 0.7, "lpips": 0.3, "num_images": 3, "images": []})
    )
    out = tmp_path / "docs" / "spiral.gif"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.spiral_picture",
            f"--train_dir={tmp_path / 'run'}",
            "--every=2",
            f"--out={out}",
        ],
        check=True,
        capture_output=True,
    )
    frames = iio.imread(out, index=None)
    assert frames.shape[:3] == (3, 6, 18)
    for frame, colour in zip(frames, colours[::2], strict=True):
        np.testing.assert_array_equal(
            frame[..., :3],
            spiral_picture.side_by_side(_flat(6, 8, colour), _flat(6, 8, (0, 0, 255))),
        )
    record = json.loads(out.with_suffix(".json").read_text())
    assert (record["step"], record["frames"], record["of_frames"]) == (300, 3, 5)
    assert (record["test_psnr"], record["test_views"]) == (21.5, 3)
