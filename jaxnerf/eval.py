"""Evaluates a trained run: renders a split, writes images and PSNR/SSIM.

    python -m jaxnerf.eval --train_dir=runs/lego [--split=test] [--chunk=4096]

Restores the newest checkpoint and the run's saved config, renders every image of
the split, and writes train_dir/eval_<split>_<step>/ with rgb_*, depth_* and acc_*
PNGs and metrics.json (mean psnr and ssim at the top, then one row per image; with
the occupancy sampler also the network evaluations per ray, samples_per_ray).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import imageio.v3 as iio
import numpy as np
from absl import app, flags

from jaxnerf import checkpoints, datasets, metrics, model, parallel, training
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main


def to_uint8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_image(depth: np.ndarray, acc: np.ndarray, near: float, far: float) -> np.ndarray:
    """[H, W] depth -> [H, W] in [0, 1]: near bright, far dark, empty space black."""
    return np.clip((far - depth) / (far - near), 0.0, 1.0) * np.clip(acc, 0.0, 1.0)


def evaluate(
    config: Config,
    params: model.Params,
    step: int,
    split_name: str = "test",
    chunk: int | None = None,
    max_images: int = 0,
    out_root: str | pathlib.Path | None = None,
    grid=None,
) -> dict:
    """Renders a split, writes its images and metrics.json, returns the metrics.

    max_images: evaluate only the first max_images images (0: all).
    out_root: where eval_<split>_<step> goes (default: the run's train_dir).
    grid: the run's occupancy grid (train state), for the occupancy sampler.

    Each chunk of rays is split over every device (of every process, in a
    multi-process run, where all processes call this and process 0 writes).
    """
    split = datasets.load_split(config, split_name)
    count = len(split.names) if max_images <= 0 else min(max_images, len(split.names))
    out_dir = pathlib.Path(out_root or config.train_dir) / f"eval_{split_name}_{step}"
    writes = parallel.is_main_process()
    if writes:
        out_dir.mkdir(parents=True, exist_ok=True)
    chunk = chunk or config.chunk
    mesh = parallel.device_mesh()
    params = parallel.replicate(params, mesh)
    rows = []
    start = time.perf_counter()
    for i in range(count):
        rays = datasets.camera_rays(
            split.height, split.width, split.focal, split.camera_to_worlds[i], config
        )

        rendered = model.render_image(params, rays, config, chunk, mesh, grid)
        truth = split.images[i]
        row = {
            "image": split.names[i],
            "psnr": metrics.psnr(rendered["rgb"], truth),
            "ssim": metrics.ssim(rendered["rgb"], truth),
        }
        if "samples" in rendered:  # The occupancy sampler's network evaluations per ray.
            row["samples_per_ray"] = float(np.mean(rendered["samples"]))
        rows.append(row)
        if writes:
            iio.imwrite(out_dir / f"rgb_{i:03d}.png", to_uint8(rendered["rgb"]))
            depth = depth_image(rendered["depth"], rendered["acc"], config.near, config.far)
            iio.imwrite(out_dir / f"depth_{i:03d}.png", to_uint8(depth))
            iio.imwrite(out_dir / f"acc_{i:03d}.png", to_uint8(rendered["acc"]))
        elapsed = time.perf_counter() - start
        print(
            f"[eval {split_name}] image {i + 1}/{count}  psnr {row['psnr']:.2f}  "
            f"ssim {row['ssim']:.4f}  ({elapsed / (i + 1):.1f} s/image)",
            flush=True,
        )
    result = {
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "split": split_name,
        "step": step,
        "num_images": count,
        "seconds_per_image": (time.perf_counter() - start) / count,
        "images": rows,
    }
    if rows and "samples_per_ray" in rows[0]:
        result["samples_per_ray"] = float(np.mean([r["samples_per_ray"] for r in rows]))
    if writes:
        tmp = out_dir / "metrics.json.tmp"
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(out_dir / "metrics.json")
    print(
        f"[eval {split_name}] step {step}: mean PSNR {result['psnr']:.2f} dB, "
        f"mean SSIM {result['ssim']:.4f} over {count} images -> {out_dir}",
        flush=True,
    )
    return result


def restore_run(train_dir: str, data_dir: str = "") -> tuple[Config, training.TrainState]:
    """The saved config and newest train state of a run folder."""
    run = pathlib.Path(train_dir)
    if not (run / "config.json").is_file():
        raise ConfigError(f"{run} holds no config.json: pass the --train_dir of a training run.")
    config = Config.load(run / "config.json")
    config = dataclasses.replace(config, train_dir=str(run), data_dir=data_dir or config.data_dir)
    checkpointer = checkpoints.Checkpointer(run, config.keep_checkpoints)
    if checkpointer.latest_step() is None:
        raise ConfigError(f"{run} holds no checkpoint yet; train first (python -m jaxnerf.train).")
    # The newest intact checkpoint: a damaged newer one is reported and skipped (the
    # trainer, on resuming, moves it aside).
    state, _ = checkpointer.restore_newest(training.init_state(config))
    checkpointer.close()
    return config, state


def define_flags() -> None:
    flags.DEFINE_string("train_dir", None, "Run folder written by jaxnerf.train.")
    flags.DEFINE_string("data_dir", "", "Scene folder (default: the one the run trained on).")
    flags.DEFINE_enum("split", "test", list(datasets.SPLITS), "Split to evaluate.")
    flags.DEFINE_integer("chunk", 0, "Rays per rendering chunk (0: the run's config).")
    flags.DEFINE_integer("max_images", 0, "Evaluate only the first N images (0: all).")
    flags.mark_flag_as_required("train_dir")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise ConfigError(f"Unexpected arguments {argv[1:]}; flags look like --name=value.")
    from jaxnerf.train import quiet_library_logs

    quiet_library_logs()
    FLAGS = flags.FLAGS
    if FLAGS.chunk < 0 or FLAGS.max_images < 0:
        raise ConfigError("--chunk and --max_images must be >= 0.")
    config, state = restore_run(FLAGS.train_dir, FLAGS.data_dir)
    evaluate(
        config,
        state.params,
        int(state.step),
        FLAGS.split,
        FLAGS.chunk,
        FLAGS.max_images,
        grid=state.grid,
    )


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
