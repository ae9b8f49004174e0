"""The scene a config names: its dataset's reader (and that of its --near/--far where
they are data), the --num_train_images choice, and the rays and pixels of a split.

The readers (jaxnerf/scenes/blender_reader.py, llff_reader.py, deepvoxels_reader.py) check
every file they read (jaxnerf/scenes/reading.py); this module reads no file itself.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf import rays as rays_lib
from jaxnerf.scenes.blender_reader import count_blender, load_blender
from jaxnerf.scenes.deepvoxels_reader import (
    count_deepvoxels,
    deepvoxels_config_bounds,
    load_deepvoxels,
)
from jaxnerf.scenes.llff_reader import capture_size, count_llff, load_llff
from jaxnerf.scenes.reading import SceneSplit, evenly_spaced
from jaxnerf.scenes.scene_options import BoundsReader


def bounds_reader_of(dataset: str) -> BoundsReader | None:
    """The function of --data_dir reading the --near/--far of the dataset's scenes, where
    they are data (DeepVoxels: the NeRF code's rule, the mean distance of the train
    cameras from the origin -/+ 1); None where they are flags (Blender, LLFF).

    config_from_flags and the sweep planner fill the unset --near/--far with it
    (config_flags.with_default_bounds).
    """
    return deepvoxels_config_bounds if dataset == "deepvoxels" else None


def chosen_train_images(config: Config) -> np.ndarray | None:
    """Positions among the training images of the --num_train_images ones; None: all.

    The choice is evenly_spaced over the split's images in their reader's order (the
    frames of transforms_train.json; sorted file names for LLFF and DeepVoxels).
    """
    if not config.num_train_images:
        return None
    total = _count_split(config, "train")
    if config.num_train_images > total:
        raise ConfigError(
            f"--num_train_images={config.num_train_images} but the training split of "
            f"{config.data_dir} holds {total} images; pass at most {total} (0: all)."
        )
    return evenly_spaced(total, config.num_train_images)


def native_size(config: Config) -> tuple[int, int]:
    """(width, height) of the scene's own images: LLFF's capture size (poses_bounds.npy),
    else the first training image's."""
    if config.dataset == "llff":
        return capture_size(config.data_dir)
    reader = load_deepvoxels if config.dataset == "deepvoxels" else load_blender
    split = reader(config.data_dir, "train", 1, config.white_background, (0, 1))
    return split.width, split.height


def image_factor(config: Config) -> int:
    """The integer factor the scene's images are downsampled by: --factor, or with
    --image_width the one that brings the scene's own width to it. Raises ConfigError
    naming both sizes when the width does not divide the scene's."""
    if not config.image_width:
        return config.factor
    width, height = native_size(config)
    factor = width // config.image_width
    if factor < 1 or width % config.image_width or height % factor:
        fits = [w for w in range(width, 0, -1) if width % w == 0 and height % (width // w) == 0]
        raise ConfigError(
            f"--image_width={config.image_width} does not divide the images of "
            f"{config.data_dir}, which are {width}x{height}: pick a width that divides both "
            f"sides by one integer, e.g. {', '.join(map(str, fits[:6]))}."
        )
    return factor


def resolution_text(config: Config) -> str:
    """How the flags set the image size, for messages: '--factor=4', or
    '--image_width=200 (factor 4)'."""
    if not config.image_width:
        return f"--factor={config.factor}"
    return f"--image_width={config.image_width} (factor {image_factor(config)})"


def load_split(
    config: Config, split: str, image_range: tuple[int, int] | None = None
) -> SceneSplit:
    """The split of the scene that config names, read by its dataset's reader.

    The training split holds the --num_train_images chosen images (chosen_train_images),
    downsampled by image_factor (--factor, or what --image_width asks for).
    image_range: (start, stop): only these of the split's (chosen) images; None: all.
    """
    chosen = chosen_train_images(config) if split == "train" else None
    factor = image_factor(config)
    if config.dataset == "llff":
        return load_llff(
            config.data_dir, split, factor, config.llff_hold, config.spherify,
            image_range=image_range, image_index=chosen,
        )  # fmt: skip
    reader = load_deepvoxels if config.dataset == "deepvoxels" else load_blender
    return reader(config.data_dir, split, factor, config.white_background, image_range, chosen)


def count_images(config: Config, split: str) -> int:
    """How many images load_split(config, split) holds, without reading them."""
    if split == "train" and config.num_train_images:
        return len(chosen_train_images(config))
    return _count_split(config, split)


def _count_split(config: Config, split: str) -> int:
    """How many images the split holds in the scene, without reading them."""
    if config.dataset == "deepvoxels":
        return count_deepvoxels(config.data_dir, split)
    if config.dataset == "llff":
        return count_llff(config.data_dir, split, config.llff_hold)
    return count_blender(config.data_dir, split)


def camera_rays(
    height: int, width: int, focal: float, pose: np.ndarray, config: Config
) -> rays_lib.Rays:
    """Rays of one camera as the model sees them (in NDC for forward-facing scenes).

    pose: [3, 4] or [4, 4] camera-to-world. Returns Rays with leading shape [H, W].
    """
    ndc_size = (height, width) if config.use_ndc else None
    return rays_lib.camera_rays(height, width, focal, pose, config.pixel_centers, ndc_size, focal)


def split_rays(split: SceneSplit, config: Config) -> tuple[rays_lib.Rays, np.ndarray]:
    """All rays of a split and their pixel colours, flattened.

    Returns: (Rays with leading shape [num_images * height * width], pixels
      [num_images * height * width, 3]), as numpy float32.
    """

    def one(pose):
        return camera_rays(split.height, split.width, split.focal, pose, config)

    rays = jax.jit(jax.vmap(one))(split.camera_to_worlds)
    rays = jax.tree.map(lambda x: np.asarray(x).reshape(-1, 3), rays)
    return rays, split_pixels(split, config)


def grid_box_warnings(split: SceneSplit, config: Config, rays_per_side: int = 64) -> list[str]:
    """What looks wrong about the occupancy grid's box for a split's cameras.

    World rays: cameras inside the box, or none looking at it (grid.box_warnings).
    NDC rays: rays leaving the box between near and far (grid.ndc_box_warnings),
    checked on the rays of each camera shrunk to about rays_per_side pixels a side
    (the same field of view, so the same spread of rays at a fraction of the memory).
    """
    if config.scene_contraction:  # The contracted box holds all of space.
        return []
    if not config.use_ndc:
        return grid_lib.box_warnings(config.grid_bounds, split.camera_to_worlds)
    shrink = max(1, min(split.height, split.width) // rays_per_side)
    height, width = split.height // shrink, split.width // shrink

    def one(pose):
        return camera_rays(height, width, split.focal * width / split.width, pose, config)

    rays = jax.jit(jax.vmap(one))(split.camera_to_worlds)
    origins, directions = (np.asarray(x).reshape(-1, 3) for x in (rays.origins, rays.directions))
    return grid_lib.ndc_box_warnings(
        config.grid_bounds, origins, directions, config.near, config.far
    )


def split_pixels(split: SceneSplit, config: Config) -> np.ndarray:
    """The training targets of a split's pixels, flattened.

    Returns: [num_pixels, 3] float32 RGB composited on the background; with
      --random_background, [num_pixels, 4]: RGB composited on black (premultiplied by
      alpha) and alpha, so that the train step composites them on its own draws.
    """
    rgb = split.images.reshape(-1, 3)
    if not config.random_background:
        return rgb
    alpha = np.ones_like(rgb[:, :1]) if split.alpha is None else split.alpha.reshape(-1, 1)
    premultiplied = rgb - (1.0 - alpha) if config.white_background else rgb
    return np.concatenate([np.clip(premultiplied, 0.0, 1.0), alpha], axis=-1)
