"""The validation view that training renders every --val_every steps: the first image of
the scene's val split at 1/--val_factor of the training size, rendered with the current
parameters, and its panel (ground truth | render | depth) in train_dir/val/.

Rendering is deterministic and draws no random numbers, so a run that renders it trains
exactly as one that does not. In a multi-process run every process renders (each chunk
of rays is split over all devices) and process 0 writes.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib

import imageio.v3 as iio
import numpy as np

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, DataError, TrainingError
from jaxnerf.export.images import depth_colors, to_uint8
from jaxnerf.metrics import image_quality
from jaxnerf.nerf import model
from jaxnerf.nerf.rays import Rays
from jaxnerf.runs import attempt_fence
from jaxnerf.scenes import datasets, reading

FOLDER = "val"


@dataclasses.dataclass(frozen=True)
class ValidationView:
    """truth: [H, W, 3] float32 RGB in [0, 1]; rays: Rays of leading shape [H, W];
    name: the image file it comes from."""

    truth: np.ndarray
    rays: Rays
    name: str


def load_validation_view(config: Config) -> ValidationView:
    """The first val image, area-averaged by --val_factor, and its camera's rays (the focal
    length scaled with the image, so the field of view is the image's)."""
    try:
        split = datasets.load_split(config, "val", image_range=(0, 1))
    except DataError as e:
        raise ConfigError(
            f"--val_every renders the first image of the val split, which cannot be read: {e}"
        ) from None
    factor = config.val_factor
    if split.height % factor or split.width % factor:
        raise ConfigError(
            f"--val_factor={factor} does not divide the {split.width}x{split.height} size of "
            f"the val image {split.names[0]} (at {datasets.resolution_text(config)}); pick a "
            "divisor of both (1: the training size)."
        )
    height, width = split.height // factor, split.width // factor
    truth = reading.downsample(split.images[:1], factor)[0]
    rays = datasets.camera_rays(
        height, width, split.focal / factor, split.camera_to_worlds[0], config
    )
    return ValidationView(truth.astype(np.float32), rays, split.names[0])


def panel(truth: np.ndarray, rendered: dict, near: float, far: float) -> np.ndarray:
    """[H, 3 W, 3] uint8: the truth, the render and its depth (colour-mapped from near to
    far, empty space black) side by side.

    truth: [H, W, 3] RGB in [0, 1]; rendered: render_image's output for the same view.
    """
    depth = depth_colors(rendered["depth"], rendered["acc"], near, far)
    return np.concatenate([to_uint8(truth), to_uint8(rendered["rgb"]), to_uint8(depth)], 1)


def render_validation(
    view: ValidationView, trained: model.TrainedModel, config: Config, mesh=None
) -> tuple[np.ndarray, float]:
    """The view's panel and the PSNR of its render by the trained model."""
    rendered = model.render_image(trained, view.rays, config, config.chunk, mesh)
    return panel(view.truth, rendered, config.near, config.far), image_quality.psnr(
        rendered["rgb"], view.truth
    )


def panel_path(train_dir: str | os.PathLike, step: int) -> pathlib.Path:
    return pathlib.Path(train_dir) / FOLDER / f"step_{step:06d}.png"


def write_panel(path: pathlib.Path, image: np.ndarray) -> None:
    """Writes the PNG whole or not at all (a temporary file, then a rename)."""
    attempt_fence.check(str(path))
    tmp = path.with_name(path.name + ".tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        iio.imwrite(tmp, image, extension=".png")
        os.replace(tmp, path)
    except OSError as e:
        raise TrainingError(
            f"Cannot write {path} ({e}). Free some disk space and run the same command again "
            "to resume from the newest checkpoint."
        ) from None
