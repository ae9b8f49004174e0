"""A picture of a run's test views: ground truth | render | depth, one row a view.

    python -m experiments.views_picture --train_dir=runs/lego_hash \
        --views=0,60,120 --out=docs/lego_hash_test.png

Reads the run's newest evaluation (eval_test_<step>/rgb_*.png and depth_*.png, as
jaxnerf.eval writes them) and the test split's images (composited as the run trained),
and writes the picture and, beside it, <out>.json: which run, step and views made it,
with those views' PSNR and SSIM, so that a picture in the docs says where it came from.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.export.images import to_uint8
from jaxnerf.reports import run_folders
from jaxnerf.scenes import datasets


def define_flags() -> None:
    """The flags, defined only when run as a script (tests import the module)."""
    flags.DEFINE_string("train_dir", "", "A run folder with an evaluation of the test split.")
    flags.DEFINE_list("views", ["0", "1", "2"], "Test views to show, by index.")
    flags.DEFINE_string("out", "", "The PNG to write (its .json goes beside it).")
    flags.DEFINE_string("data_dir", "", "The scene, if not where config.json says.")


def picture(truths: list[np.ndarray], renders: list[np.ndarray], depths: list[np.ndarray]):
    """[views x H, 3 W, 3] uint8: each row truth | render | depth, 2 white pixels apart."""
    gap = 2
    rows = []
    for truth, render, depth in zip(truths, renders, depths, strict=True):
        height = truth.shape[0]
        white = np.full((height, gap, 3), 255, np.uint8)
        rows.append(np.concatenate([truth, white, render, white, depth], axis=1))
    spacer = np.full((gap, rows[0].shape[1], 3), 255, np.uint8)
    stacked = [part for row in rows for part in (row, spacer)][:-1]
    return np.concatenate(stacked, axis=0)


def _rgb(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] of a grey ([H, W]) or RGB(A) image."""
    return np.repeat(image[..., None], 3, axis=-1) if image.ndim == 2 else image[..., :3]


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    if not FLAGS.train_dir or not FLAGS.out:
        raise ConfigError("Give --train_dir (a run folder) and --out (the PNG to write).")
    run_dir = pathlib.Path(FLAGS.train_dir)
    config = Config.load(run_dir / "config.json")
    if FLAGS.data_dir:
        config = dataclasses.replace(config, data_dir=FLAGS.data_dir)
    newest = run_folders.newest_test_metrics(run_dir)
    if newest is None:
        raise ConfigError(f"{run_dir} has no evaluation: run python -m jaxnerf.eval first.")
    step, metrics = newest
    eval_dir = run_dir / f"eval_test_{step}"
    views = [int(v) for v in FLAGS.views]
    split = datasets.load_split(config, "test")
    missing = [v for v in views if not (eval_dir / f"rgb_{v:03d}.png").is_file()]
    if missing or max(views) >= len(split.images):
        raise ConfigError(f"{eval_dir} holds no render of the views {missing or views}.")
    truths = [to_uint8(split.images[v]) for v in views]
    renders = [iio.imread(eval_dir / f"rgb_{v:03d}.png")[..., :3] for v in views]
    depths = [_rgb(iio.imread(eval_dir / f"depth_{v:03d}.png")) for v in views]
    out = pathlib.Path(FLAGS.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, picture(truths, renders, depths))
    rows = metrics["images"]
    record = {
        "train_dir": str(run_dir),
        "step": step,
        "views": views,
        "psnr": [rows[v]["psnr"] for v in views],
        "ssim": [rows[v]["ssim"] for v in views],
        "split_psnr": metrics["psnr"],
        "split_views": metrics["num_images"],
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"Wrote {out} (views {views} of {run_dir}, step {step}) and its .json")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
