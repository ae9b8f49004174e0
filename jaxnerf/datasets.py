"""Readers that turn scene files into numpy arrays of images, poses and rays.

Every problem with the files raises DataError naming the file and what to do.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib

import imageio.v3 as iio
import jax
import numpy as np

from jaxnerf import rays as rays_lib
from jaxnerf.errors import DataError

SPLITS = ("train", "val", "test")


@dataclasses.dataclass(frozen=True)
class SceneSplit:
    """The images of one split and their cameras.

    images: [num_images, height, width, 3] float32 RGB in [0, 1].
    camera_to_worlds: [num_images, 4, 4] float32 poses (OpenGL convention).
    focal: focal length in pixels (after downsampling).
    names: [num_images] image file paths, for reports.
    """

    images: np.ndarray
    camera_to_worlds: np.ndarray
    focal: float
    names: tuple[str, ...]

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]


def downsample(images: np.ndarray, factor: int) -> np.ndarray:
    """Area-averages [N, H, W, C] images by an integer factor (H, W divisible by it)."""
    if factor == 1:
        return images
    n, h, w, c = images.shape
    return images.reshape(n, h // factor, factor, w // factor, factor, c).mean(axis=(2, 4))


def _read_json(path: pathlib.Path) -> dict:
    if not path.is_file():
        raise DataError(
            f"Missing {path}. A Blender-format scene folder holds transforms_train.json, "
            "transforms_val.json and transforms_test.json; check --data_dir."
        )
    try:
        with open(path) as f:
            meta = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path} is not valid JSON ({e}). Fix or re-download the file.") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path} must hold a JSON object with 'camera_angle_x' and 'frames'.")
    return meta


def _read_rgba(path: pathlib.Path) -> np.ndarray:
    """[H, W, 4] float32 in [0, 1] (an RGB file gets alpha 1)."""
    if not path.is_file():
        raise DataError(f"Missing image {path}, named by a frame's file_path in the transforms.")
    try:
        image = iio.imread(path)
    except Exception as e:  # imageio raises many types for undecodable files.
        raise DataError(f"Cannot read image {path} ({e}). Is it a valid PNG?") from None
    if image.dtype != np.uint8:
        raise DataError(f"{path} is {image.dtype}; 8-bit images are expected.")
    if image.ndim != 3 or image.shape[-1] not in (3, 4):
        raise DataError(f"{path} has shape {image.shape}; RGB or RGBA images are expected.")
    image = image.astype(np.float32) / 255.0
    if image.shape[-1] == 3:
        image = np.concatenate([image, np.ones_like(image[..., :1])], axis=-1)
    return image


def _frame_pose(frame: object, index: int, path: pathlib.Path) -> tuple[str, np.ndarray]:
    if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
        raise DataError(f"{path}: frame {index} needs 'file_path' and 'transform_matrix'.")
    if not isinstance(frame["file_path"], str):
        raise DataError(f"{path}: frame {index} 'file_path' must be a string.")
    try:
        pose = np.asarray(frame["transform_matrix"], dtype=np.float32)
    except (TypeError, ValueError):
        raise DataError(f"{path}: frame {index} 'transform_matrix' is not numeric.") from None
    if pose.shape != (4, 4):
        raise DataError(
            f"{path}: frame {index} 'transform_matrix' has shape {pose.shape}, expected 4x4."
        )
    if not np.all(np.isfinite(pose)):
        raise DataError(f"{path}: frame {index} 'transform_matrix' has non-finite values.")
    return frame["file_path"], pose


def load_blender(
    data_dir: str | os.PathLike, split: str, factor: int = 1, white_background: bool = True
) -> SceneSplit:
    """Reads one split of a scene in the nerf_synthetic (Blender) layout.

    data_dir: folder with transforms_{split}.json and the PNGs its frames name.
    split: 'train', 'val' or 'test'.
    factor: integer downsampling factor; must divide the image size.
    white_background: composite RGBA on white (else on black).
    """
    root = pathlib.Path(data_dir)
    if not root.exists():
        raise DataError(f"Data folder {root} does not exist; check --data_dir.")
    if not root.is_dir():
        raise DataError(f"--data_dir {root} is a file; it must be the scene's folder.")
    if split not in SPLITS:
        raise DataError(f"Unknown split {split!r}; use one of {SPLITS}.")
    json_path = root / f"transforms_{split}.json"
    meta = _read_json(json_path)
    angle = meta.get("camera_angle_x")
    if isinstance(angle, bool) or not isinstance(angle, (int, float)):
        raise DataError(f"{json_path}: 'camera_angle_x' (radians, a number) is missing or invalid.")
    if not 0 < angle < math.pi:
        raise DataError(f"{json_path}: 'camera_angle_x' is {angle}; it must be in (0, pi).")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{json_path}: 'frames' must be a non-empty list.")

    images, poses, names = [], [], []
    for index, frame in enumerate(frames):
        file_path, pose = _frame_pose(frame, index, json_path)
        image_path = root / (file_path if file_path.endswith(".png") else file_path + ".png")
        image = _read_rgba(image_path)
        if images and image.shape != images[0].shape:
            raise DataError(
                f"{image_path} is {image.shape[1]}x{image.shape[0]} but {names[0]} is "
                f"{images[0].shape[1]}x{images[0].shape[0]}; all images must be one size."
            )
        images.append(image)
        poses.append(pose)
        names.append(str(image_path))

    rgba = np.stack(images)
    alpha = rgba[..., 3:]
    rgb = rgba[..., :3] * alpha + (1.0 - alpha if white_background else 0.0)
    height, width = rgb.shape[1:3]
    if height % factor or width % factor:
        raise DataError(
            f"--factor={factor} does not divide the image size {width}x{height} of {root}."
        )
    rgb = downsample(rgb, factor)
    focal = 0.5 * width / math.tan(0.5 * angle) / factor
    return SceneSplit(rgb.astype(np.float32), np.stack(poses), float(focal), tuple(names))


def split_rays(split: SceneSplit, pixel_centers: bool = False) -> tuple[rays_lib.Rays, np.ndarray]:
    """All rays of a split and their pixel colours, flattened.

    Returns: (Rays with leading shape [num_images * height * width], pixels
      [num_images * height * width, 3]), as numpy float32.
    """

    def one(pose):
        return rays_lib.generate_rays(split.height, split.width, split.focal, pose, pixel_centers)

    rays = jax.jit(jax.vmap(one))(split.camera_to_worlds)
    rays = jax.tree.map(lambda x: np.asarray(x).reshape(-1, 3), rays)
    return rays, split.images.reshape(-1, 3)
