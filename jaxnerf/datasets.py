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
from jaxnerf.config import Config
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
    bounds: np.ndarray | None = None  # [num_images, 2] near/far depths (LLFF only).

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
    data_dir: str | os.PathLike,
    split: str,
    factor: int = 1,
    white_background: bool = True,
    image_range: tuple[int, int] | None = None,
) -> SceneSplit:
    """Reads one split of a scene in the nerf_synthetic (Blender) layout.

    data_dir: folder with transforms_{split}.json and the PNGs its frames name.
    split: 'train', 'val' or 'test'.
    factor: integer downsampling factor; must divide the image size.
    white_background: composite RGBA on white (else on black).
    image_range: (start, stop): read only these frames of the split (a process's
      share of a multi-host run); None: all.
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

    selected = range(len(frames))[slice(*image_range)] if image_range else range(len(frames))
    images, poses, names = [], [], []
    for index, frame in enumerate(frames):
        file_path, pose = _frame_pose(frame, index, json_path)
        if index not in selected:
            continue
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


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def look_frame(backward: np.ndarray, up: np.ndarray, position: np.ndarray) -> np.ndarray:
    """[4, 4] camera-to-world with +z along `backward`, +y near `up`, at `position`."""
    z = _normalize(backward)
    x = _normalize(np.cross(up, z))
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :4] = np.stack([x, y, z, position], axis=1)
    return pose


def average_pose(poses: np.ndarray) -> np.ndarray:
    """[N, 4, 4] -> [4, 4]: mean position, mean backward axis, mean up axis."""
    return look_frame(poses[:, :3, 2].sum(0), poses[:, :3, 1].sum(0), poses[:, :3, 3].mean(0))


def recenter_poses(poses: np.ndarray) -> np.ndarray:
    """Expresses [N, 4, 4] poses in the frame of their average pose (which becomes I)."""
    return np.linalg.inv(average_pose(poses)) @ poses


def spherify_poses(poses: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Recentres a 360-degree capture on the point nearest all optical axes.

    The new frame's z axis points from that point to the mean camera position; the
    poses and bounds are scaled so the cameras lie at RMS distance 1.
    poses: [N, 4, 4]; bounds: [N, 2]. Returns the new poses and bounds.
    """
    axes = poses[:, :3, 2]
    positions = poses[:, :3, 3]
    # Least squares for the point minimising the summed squared distance to the axes.
    projectors = np.eye(3) - axes[:, :, None] * axes[:, None, :]
    center = np.linalg.solve(projectors.sum(0), (projectors @ positions[:, :, None]).sum(0))[:, 0]
    up = _normalize((positions - center).mean(0))
    side = _normalize(np.cross([0.1, 0.2, 0.3], up))
    frame = np.eye(4)
    frame[:3, :4] = np.stack([side, np.cross(up, side), up, center], axis=1)
    poses = np.linalg.inv(frame) @ poses
    scale = 1.0 / np.sqrt(np.mean(np.sum(poses[:, :3, 3] ** 2, -1)))
    poses[:, :3, 3] *= scale
    return poses, bounds * scale


def _image_files(folder: pathlib.Path) -> list[pathlib.Path]:
    suffixes = {".png", ".jpg", ".jpeg"}
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes)


def load_llff(
    data_dir: str | os.PathLike,
    split: str,
    factor: int = 8,
    hold_every: int = 8,
    spherify: bool = False,
    bd_factor: float = 0.75,
    image_range: tuple[int, int] | None = None,
) -> SceneSplit:
    """Reads one split of a forward-facing LLFF capture (poses_bounds.npy + images).

    As in the paper's code: the pose axes are reordered from LLFF's [down, right,
    backwards] to OpenGL's [right, up, backwards]; the scene is scaled so the
    nearest bound sits at 1 / bd_factor; poses are recentred on their average (or
    spherified); every hold_every-th image is the test split (val is the same).

    factor: images come from images_{factor}/, or from images/ downsampled by
      area averaging when that folder is absent.
    image_range: (start, stop): read only these images of the split (a process's
      share of a multi-host run; the poses are still normalised over all); None: all.
    """
    root = pathlib.Path(data_dir)
    if not root.is_dir():
        raise DataError(f"Data folder {root} does not exist or is not a folder; check --data_dir.")
    poses_path = root / "poses_bounds.npy"
    if not poses_path.is_file():
        raise DataError(f"Missing {poses_path}: an LLFF scene holds poses_bounds.npy and images.")
    try:
        raw = np.load(poses_path)
    except Exception as e:  # numpy raises ValueError, EOFError, OSError, ...
        raise DataError(f"Cannot read {poses_path} ({e}); is it truncated?") from None
    if raw.ndim != 2 or raw.shape[1] != 17 or not np.all(np.isfinite(raw)):
        raise DataError(
            f"{poses_path} has shape {raw.shape}; expected [num_images, 17] finite values "
            "(a 3x5 pose-and-intrinsics matrix and near/far bounds per image)."
        )
    folder = root / f"images_{factor}"
    downsample_by = 1
    if not folder.is_dir():
        folder, downsample_by = root / "images", factor
        if not folder.is_dir():
            raise DataError(f"Neither {root}/images_{factor} nor {folder} exists; check --factor.")
    files = _image_files(folder)
    if len(files) != raw.shape[0]:
        raise DataError(
            f"{folder} holds {len(files)} images but {poses_path} has {raw.shape[0]} poses; "
            "they must match one to one (sorted by file name)."
        )
    index = _llff_split_index(len(raw), hold_every, split, root)
    if image_range:
        index = index[slice(*image_range)]
    images = []
    for path in (files[i] for i in index):
        rgba = _read_rgba(path)
        if images and rgba.shape[:2] != images[0].shape[:2]:
            raise DataError(f"{path} is {rgba.shape[1]}x{rgba.shape[0]}; all images must match.")
        images.append(rgba[..., :3])
    images = np.stack(images)
    if images.shape[1] % downsample_by or images.shape[2] % downsample_by:
        raise DataError(f"--factor={factor} does not divide the size of the images in {folder}.")
    images = downsample(images, downsample_by)

    matrices = raw[:, :15].reshape(-1, 3, 5)
    full_height, full_width, full_focal = matrices[0, :, 4]
    focal = float(full_focal * images.shape[2] / full_width)
    # LLFF columns are [down, right, backwards]; OpenGL wants [right, up, backwards].
    rotation = np.stack([matrices[:, :, 1], -matrices[:, :, 0], matrices[:, :, 2]], axis=-1)
    poses = np.tile(np.eye(4), (len(raw), 1, 1))
    poses[:, :3, :3] = rotation
    poses[:, :3, 3] = matrices[:, :, 3]
    bounds = raw[:, 15:17].copy()
    scale = 1.0 / (bounds.min() * bd_factor)
    poses[:, :3, 3] *= scale
    bounds *= scale
    if spherify:
        poses, bounds = spherify_poses(poses, bounds)
    else:
        poses = recenter_poses(poses)
    return SceneSplit(
        images.astype(np.float32),
        poses[index].astype(np.float32),
        focal,
        tuple(str(files[i]) for i in index),
        bounds[index].astype(np.float32),
    )


def _llff_split_index(
    num_images: int, hold_every: int, split: str, root: pathlib.Path
) -> np.ndarray:
    """Indices of a split's images among all of an LLFF capture's (sorted) images."""
    test_index = np.arange(num_images)[::hold_every] if hold_every > 0 else np.array([], int)
    if split == "train":
        index = np.setdiff1d(np.arange(num_images), test_index)
    elif split in ("test", "val"):
        index = test_index
    else:
        raise DataError(f"Unknown split {split!r}; use one of {SPLITS}.")
    if len(index) == 0:
        raise DataError(f"The {split} split of {root} is empty; check --llff_hold.")
    return index


def load_split(
    config: Config, split: str, image_range: tuple[int, int] | None = None
) -> SceneSplit:
    """The split of the scene that config names, read by its dataset's reader.

    image_range: (start, stop): only these images of the split; None: all.
    """
    if config.dataset == "llff":
        return load_llff(
            config.data_dir, split, config.factor, config.llff_hold, config.spherify,
            image_range=image_range,
        )  # fmt: skip
    return load_blender(config.data_dir, split, config.factor, config.white_background, image_range)


def count_images(config: Config, split: str) -> int:
    """How many images the split holds, without reading them."""
    root = pathlib.Path(config.data_dir)
    if not root.is_dir():
        what = "is a file; it must be the scene's folder" if root.exists() else "does not exist"
        raise DataError(f"Data folder {root} {what}; check --data_dir.")
    if config.dataset == "llff":
        poses_path = root / "poses_bounds.npy"
        try:
            num_poses = len(np.load(poses_path))
        except Exception as e:  # Missing, truncated: the reader says which.
            raise DataError(f"Cannot read {poses_path} ({e}); check --data_dir.") from None
        return len(_llff_split_index(num_poses, config.llff_hold, split, root))
    frames = _read_json(root / f"transforms_{split}.json").get("frames")
    if not isinstance(frames, list) or not frames:
        raise DataError(f"{root / f'transforms_{split}.json'}: 'frames' must be a non-empty list.")
    return len(frames)


def camera_rays(
    height: int, width: int, focal: float, pose: np.ndarray, config: Config
) -> rays_lib.Rays:
    """Rays of one camera as the model sees them (in NDC for forward-facing scenes).

    pose: [3, 4] or [4, 4] camera-to-world. Returns Rays with leading shape [H, W].
    """
    rays = rays_lib.generate_rays(height, width, focal, pose, config.pixel_centers)
    if config.use_ndc:
        rays = rays_lib.ndc_rays(rays, height, width, focal)
    return rays


def split_rays(split: SceneSplit, config: Config) -> tuple[rays_lib.Rays, np.ndarray]:
    """All rays of a split and their pixel colours, flattened.

    Returns: (Rays with leading shape [num_images * height * width], pixels
      [num_images * height * width, 3]), as numpy float32.
    """

    def one(pose):
        return camera_rays(split.height, split.width, split.focal, pose, config)

    rays = jax.jit(jax.vmap(one))(split.camera_to_worlds)
    rays = jax.tree.map(lambda x: np.asarray(x).reshape(-1, 3), rays)
    return rays, split.images.reshape(-1, 3)
