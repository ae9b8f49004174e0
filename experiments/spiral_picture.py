"""An animated picture of a run's rendered path: RGB | depth, side by side.

    python -m jaxnerf.render --train_dir=runs/fern_hash --num_frames=60 --downscale=2
    python -m experiments.spiral_picture --train_dir=runs/fern_hash --every=2 \
        --out=docs/fern_spiral.gif

Reads the run's newest render (render_<path>_<step>/rgb_*.png and depth_*.png, as
jaxnerf.render writes them), keeps every N-th frame and writes one looping GIF and,
beside it, <out>.json: which run, render and frames made it, with the run's test figures
at that step when an evaluation exists, so that a picture in the docs says where it came
from.
"""

from __future__ import annotations

import json
import pathlib
import re

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf.errors import ConfigError, run_main
from jaxnerf.reports import run_folders


def define_flags() -> None:
    """The flags, defined only when run as a script (tests import the module)."""
    flags.DEFINE_string("train_dir", "", "A run folder with a render of jaxnerf.render.")
    flags.DEFINE_integer("every", 2, "Keep every N-th frame of the render.", lower_bound=1)
    flags.DEFINE_integer("fps", 15, "Frames per second of the picture.", lower_bound=1)
    flags.DEFINE_string("out", "", "The GIF to write (its .json goes beside it).")


_RENDER_DIR = re.compile(r"render_([a-z]+)_(\d+)")


def side_by_side(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """[H, 2 W + 2, 3] uint8: rgb | depth, 2 white pixels apart. Inputs [H, W, 3+]."""
    white = np.full((rgb.shape[0], 2, 3), 255, np.uint8)
    return np.concatenate([rgb[..., :3], white, depth[..., :3]], axis=1)


def newest_render(run_dir: pathlib.Path) -> tuple[pathlib.Path, str, int]:
    """(folder, path name, step) of the run's render with the highest step."""
    found = []
    for folder in run_dir.glob("render_*_*"):
        match = _RENDER_DIR.fullmatch(folder.name)
        if match and folder.is_dir() and (folder / "rgb_000.png").is_file():
            found.append((int(match.group(2)), match.group(1), folder))
    if not found:
        raise ConfigError(
            f"{run_dir} holds no render: run python -m jaxnerf.render --train_dir={run_dir} first."
        )
    step, path_name, folder = max(found)
    return folder, path_name, step


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    if not FLAGS.train_dir or not FLAGS.out:
        raise ConfigError("Give --train_dir (a run folder) and --out (the GIF to write).")
    run_dir = pathlib.Path(FLAGS.train_dir)
    folder, path_name, step = newest_render(run_dir)
    count = len(list(folder.glob("rgb_*.png")))
    kept = list(range(0, count, FLAGS.every))
    frames = []
    for index in kept:
        depth_file = folder / f"depth_{index:03d}.png"
        if not depth_file.is_file():
            raise ConfigError(f"{depth_file} is missing: render the run again.")
        frames.append(
            side_by_side(iio.imread(folder / f"rgb_{index:03d}.png"), iio.imread(depth_file))
        )
    out = pathlib.Path(FLAGS.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(out, np.stack(frames), duration=1000 / FLAGS.fps, loop=0)
    record = {
        "train_dir": str(run_dir),
        "render": folder.name,
        "path": path_name,
        "step": step,
        "every": FLAGS.every,
        "frames": len(kept),
        "of_frames": count,
    }
    config_file = run_dir / "config.json"
    if config_file.is_file():
        config = json.loads(config_file.read_text())
        record["data_dir"] = config.get("data_dir")
        record["encoding"] = config.get("encoding")
    newest = run_folders.newest_test_metrics(run_dir)
    if newest is not None and newest[0] == step:
        metrics = newest[1]
        record.update(
            test_psnr=metrics["psnr"],
            test_ssim=metrics["ssim"],
            test_lpips=metrics.get("lpips"),
            test_views=metrics["num_images"],
        )
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"Wrote {out} ({len(kept)} frames of {folder}) and its .json")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
