"""Evaluation checked from its outputs: PSNR and SSIM recomputed from the written
rgb_*.png against the scene's own image files with scikit-image (not from what the
same call returned), for a Blender run and the demo's training command with its
evaluation at the end (an LLFF run's held-out views: tests/test_llff.py)."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from jaxnerf.errors import ConfigError
from jaxnerf.runs import evaluation
from jaxnerf.scenes import builtin

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The PNGs are the renders rounded to 8 bits: their metrics differ from the float
# renders' by that rounding.
PSNR_TOLERANCE_DB, SSIM_TOLERANCE = 0.05, 0.005


def _ssim(a, b):
    return structural_similarity(
        a,
        b,
        gaussian_weights=True,
        sigma=1.5,
        use_sample_covariance=False,
        data_range=1.0,
        channel_axis=-1,
    )


def _blender_truth(data_dir, frame_path):
    """The test image of a Blender frame, composited on white as the run trains."""
    rgba = iio.imread(os.path.join(data_dir, frame_path + ".png")).astype(np.float64) / 255.0
    return rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])


def _check_against_pngs(eval_dir, truths):
    saved = json.loads((eval_dir / "metrics.json").read_text())
    assert len(saved["images"]) == len(truths)
    psnrs, ssims = [], []
    for i, (row, truth) in enumerate(zip(saved["images"], truths, strict=True)):
        render = iio.imread(eval_dir / f"rgb_{i:03d}.png").astype(np.float64) / 255.0
        psnrs.append(peak_signal_noise_ratio(truth, render, data_range=1.0))
        ssims.append(_ssim(truth, render))
        assert abs(row["psnr"] - psnrs[-1]) < PSNR_TOLERANCE_DB, (row, psnrs[-1])
        assert abs(row["ssim"] - ssims[-1]) < SSIM_TOLERANCE, (row, ssims[-1])
    assert abs(saved["psnr"] - np.mean(psnrs)) < PSNR_TOLERANCE_DB
    assert abs(saved["ssim"] - np.mean(ssims)) < SSIM_TOLERANCE


def test_blender_metrics_agree_with_the_written_pngs(tiny_run):
    cfg, state = tiny_run
    data_dir = pathlib.Path(cfg.data_dir)
    evaluation.evaluate(cfg, state.model, 2, "test")
    frames = json.loads((data_dir / "transforms_test.json").read_text())["frames"]
    truths = [_blender_truth(data_dir, frame["file_path"]) for frame in frames]
    _check_against_pngs(pathlib.Path(cfg.train_dir) / "eval_test_2", truths)


@pytest.mark.slow
def test_the_demo_command_trains_and_evaluates_at_the_end(tmp_path):
    """`python -m jaxnerf.train` without --data_dir: the built-in scene, the demo preset
    (shrunk here by flags), and the evaluation at its end (--eval_at_end)."""
    tiny = [
        "--max_steps=2",
        "--batch_size=64",
        "--net_depth=2",
        "--net_width=16",
        "--skip_layer=0",
        "--net_width_viewdirs=8",
        "--num_freqs_xyz=3",
        "--num_freqs_dir=2",
        "--march_steps=64",
        "--grid_resolution=16",
        "--eval_max_images=1",
    ]
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=REPO_ROOT, JAXNERF_CACHE=str(tmp_path / "cache")
    )
    done = subprocess.run(
        [sys.executable, "-m", "jaxnerf.train", f"--train_dir={tmp_path / 'run'}", *tiny],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "No --data_dir: using the built-in scene" in done.stdout
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["sampler"] == "occupancy" and config["max_steps"] == 2  # The demo preset.
    data_dir = config["data_dir"]
    frames = json.loads(open(os.path.join(data_dir, "transforms_test.json")).read())["frames"]
    truth = _blender_truth(data_dir, frames[0]["file_path"])
    _check_against_pngs(tmp_path / "run" / "eval_test_2", [truth])


def test_images_smaller_than_the_ssim_window_are_refused_before_rendering(tiny_config, tmp_path):
    data_dir = builtin.write_builtin_scene(
        tmp_path / "s", image_size=8, num_train=1, num_val=1, num_test=1
    )
    cfg = dataclasses.replace(tiny_config, data_dir=str(data_dir), train_dir=str(tmp_path / "r"))
    with pytest.raises(ConfigError, match="are 8x8 pixels at --factor=1: SSIM's 11-pixel"):
        evaluation.evaluate(cfg, None, 0, "test")
    assert not (tmp_path / "r").exists()  # Refused before anything was written.
