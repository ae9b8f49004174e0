"""What every scene reader shares: the split it returns, and the checks of the files.

Every problem with the files raises DataError naming the file (and the frame or row)
and saying what to do; nothing the files hold reaches the rays unchecked:

- images must be RGB or RGBA (palette images are expanded); grayscale and other colour
  spaces are refused. Pixels are scaled to [0, 1] by their bit depth (8 or 16 bits;
  Pillow decodes 16-bit colour PNGs at 8-bit precision).
- poses must be finite rigid camera-to-world transforms: 4x4 with bottom row
  [0, 0, 0, 1] (or 3x4), the 3x3 part a rotation (orthonormal, determinant +1).

The readers of each layout: jaxnerf/scenes/blender_reader.py, llff_reader.py,
deepvoxels_reader.py; jaxnerf/scenes/datasets.py picks one by the config.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib

import imageio.v3 as iio
import numpy as np

from jaxnerf.errors import DataError

SPLITS = ("train", "val", "test")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# Largest |R^T R - I| entry accepted as a rotation: far above the rounding of stored
# poses (~1e-7), far below any real scale or shear.
ROTATION_TOLERANCE = 1e-2

# Pillow modes read as colour images; palette images are expanded to RGB(A) by imageio.
_COLOUR_MODES = ("RGB", "RGBA", "P")
_GRAYSCALE_MODES = ("1", "L", "LA", "La", "I", "I;16", "I;16B", "I;16L", "I;16N", "F")


@dataclasses.dataclass(frozen=True)
class SceneSplit:
    """The images of one split and their cameras.

    images: [num_images, height, width, 3] float32 RGB in [0, 1].
    camera_to_worlds: [num_images, 4, 4] float32 poses (OpenGL convention).
    focal: focal length in pixels (after downsampling).
    names: [num_images] image file paths, for reports.
    alpha: [num_images, height, width] float32 opacity of the pixels (Blender RGBA
      files, downsampled as the images); None: opaque.
    """

    images: np.ndarray
    camera_to_worlds: np.ndarray
    focal: float
    names: tuple[str, ...]
    # [num_images, 2] near/far depths: LLFF's per image; DeepVoxels' from the cameras
    # (the same for every image); None for Blender scenes.
    bounds: np.ndarray | None = None
    channels: int | None = None  # Channels of the image files: 4 RGBA, 3 RGB.
    alpha: np.ndarray | None = None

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


def composite_on_background(rgba: np.ndarray, white_background: bool) -> np.ndarray:
    """[..., 4] RGBA in [0, 1] -> [..., 3] RGB over white (else black)."""
    alpha = rgba[..., 3:]
    return rgba[..., :3] * alpha + (1.0 - alpha if white_background else 0.0)


def evenly_spaced(total: int, num: int) -> np.ndarray:
    """Positions of num of total items spread evenly: round(linspace(0, total - 1, num)).

    Position i is i (total - 1) / (num - 1) rounded to the nearest integer, halves up
    (in integer arithmetic, so no rounding of floats moves a half); the first and the
    last item are always chosen (num >= 2), and num <= total positions are distinct.
    Returns: [num] int64, increasing.
    """
    if num == 1:
        return np.zeros(1, np.int64)
    i = np.arange(num, dtype=np.int64)
    return (2 * i * (total - 1) + (num - 1)) // (2 * (num - 1))


def evenly_spaced_or_all(total: int, wanted: int) -> np.ndarray:
    """evenly_spaced(total, wanted), or every position when wanted is 0 or not below
    total (a split thinned to `wanted` views, or kept whole)."""
    if wanted <= 0 or wanted >= total:
        return np.arange(total)
    return evenly_spaced(total, wanted)


def select_images(
    index: np.ndarray,
    image_index: np.ndarray | None = None,
    image_range: tuple[int, int] | None = None,
) -> np.ndarray:
    """A split's images narrowed to the chosen ones, then to one process's share.

    index: [num_images] what identifies each image of the split (e.g. its position in
      the scene's file list). image_index: positions into index (the
      --num_train_images choice); None: all. image_range: (start, stop) of the chosen
      images (a process's share); None: all.
    """
    if image_index is not None:
        index = index[np.asarray(image_index, dtype=np.int64)]
    return index[slice(*image_range)] if image_range else index


def error_reason(error: Exception) -> str:
    """The first line of an exception's text, short enough for a one-paragraph message."""
    lines = str(error).strip().splitlines()
    text = lines[0] if lines else type(error).__name__
    return text if len(text) <= 200 else text[:200] + "..."


def fits_float32(value: float) -> bool:
    return math.isfinite(value) and abs(value) < float(np.finfo(np.float32).max)


def path_kind(path: pathlib.Path) -> str:
    """'file', 'folder', 'missing' or 'other'; DataError when the path cannot be inspected."""
    try:
        if path.is_file():
            return "file"
        if path.is_dir():
            return "folder"
        return "other" if path.exists() else "missing"
    except OSError as e:  # E.g. a name too long, or a folder without search permission.
        raise DataError(f"Cannot access {path} ({error_reason(e)}); check the path.") from None


def short_repr(value: object) -> str:
    """repr of a value read from a file, cut to a length fit for a message."""
    text = repr(value)
    return text if len(text) <= 60 else text[:60] + "..."


def pixels_to_unit(pixels: np.ndarray, path: pathlib.Path) -> np.ndarray:
    """Integer pixels -> float32 in [0, 1], scaled by their bit depth.

    pixels: [H, W, C] uint8 (divided by 255) or uint16 (divided by 65535).
    path: the image file, for the message when the type is neither.
    """
    if pixels.dtype == np.uint8:
        return pixels.astype(np.float32) / np.float32(255.0)
    if pixels.dtype == np.uint16:
        return pixels.astype(np.float32) / np.float32(65535.0)
    raise DataError(f"{path} holds {pixels.dtype} pixels; 8- or 16-bit RGB(A) images are expected.")


def read_image(path: pathlib.Path, named_by: str) -> tuple[np.ndarray, int]:
    """Reads one RGB or RGBA image file.

    named_by: what refers to the file (a frame of a transforms JSON, a folder).
    Returns: ([H, W, 4] float32 RGBA in [0, 1], alpha 1 for RGB files; the file's
      channel count, 3 or 4).
    """
    kind = path_kind(path)
    if kind == "missing":
        raise DataError(f"Missing image {path} (named by {named_by}).")
    if kind != "file":
        raise DataError(f"Image {path} is not a file (named by {named_by}).")
    try:
        with iio.imopen(path, "r", plugin="pillow") as file:
            meta = file.metadata(index=0)
            mode = meta["mode"]
            pixels = None
            if mode in _COLOUR_MODES:
                # imageio expands a palette to its RGB colours, dropping a tRNS alpha.
                expand = "RGBA" if mode == "P" and "transparency" in meta else None
                pixels = file.read(index=0, mode=expand)
    except Exception as e:  # Pillow and imageio raise many types for undecodable files.
        raise DataError(
            f"Cannot read image {path} ({error_reason(e)}): it is truncated or not a PNG/JPEG "
            f"image (named by {named_by}). Re-export or re-download it."
        ) from None
    if mode in _GRAYSCALE_MODES:
        raise DataError(
            f"{path} is a grayscale image (Pillow mode {mode}); RGB or RGBA images are "
            "expected. Convert it, e.g. with Pillow's Image.convert('RGBA')."
        )
    if pixels is None:
        raise DataError(
            f"{path} has Pillow mode {mode}; RGB or RGBA images are expected. Convert it."
        )
    if pixels.ndim != 3 or pixels.shape[-1] not in (3, 4):
        raise DataError(f"{path} has shape {pixels.shape}; RGB or RGBA images are expected.")
    channels = pixels.shape[-1]
    rgba = pixels_to_unit(pixels, path)
    if channels == 3:
        rgba = np.concatenate([rgba, np.ones_like(rgba[..., :1])], axis=-1)
    return rgba, channels


def check_pose(pose: np.ndarray, where: str) -> np.ndarray:
    """Raises DataError unless pose is a finite rigid camera-to-world transform.

    pose: [4, 4] (bottom row [0, 0, 0, 1]) or [3, 4] float64.
    where: the file and frame or row, for messages.
    Returns: the [4, 4] pose as float32.
    """
    with np.errstate(over="ignore"):
        pose32 = pose.astype(np.float32)
    if not np.all(np.isfinite(pose32)):
        raise DataError(f"{where} has non-finite values (NaN, inf or beyond float32).")
    pose = pose32.astype(np.float64)
    if pose.shape == (4, 4) and np.abs(pose[3] - [0, 0, 0, 1]).max() > 1e-3:
        raise DataError(
            f"{where} has bottom row {pose[3].tolist()}; a camera pose ends in [0, 0, 0, 1]."
        )
    rotation = pose[:3, :3]
    largest = np.abs(rotation).max()
    det = np.linalg.det(rotation)
    if largest == 0 or abs(det) <= 1e-6 * largest**3:
        raise DataError(
            f"{where} is not invertible: its 3x3 rotation part is singular (determinant "
            f"{det:.3g}). A pose is a camera-to-world rotation and position."
        )
    deviation = np.abs(rotation.T @ rotation - np.eye(3)).max()
    if deviation > ROTATION_TOLERANCE:
        raise DataError(
            f"{where} is not a rigid transform: its 3x3 part has scale or shear "
            f"(|R^T R - I| up to {deviation:.3g}). Poses must be camera-to-world rotations "
            "plus positions, without scale."
        )
    if det < 0:
        raise DataError(
            f"{where} is a reflection (determinant {det:.3g}); camera-to-world rotations "
            "have determinant +1 (right-handed axes)."
        )
    out = np.eye(4, dtype=np.float32)
    out[:3] = pose32[:3]
    return out


def scene_folder(data_dir: str | os.PathLike, split: str) -> pathlib.Path:
    """The scene folder, checked to exist and be a folder, and the split's name."""
    root = pathlib.Path(data_dir)
    if path_kind(root) == "missing":
        raise DataError(f"Data folder {root} does not exist; check --data_dir.")
    if path_kind(root) != "folder":
        raise DataError(f"--data_dir {root} is a file; it must be the scene's folder.")
    if split not in SPLITS:
        raise DataError(f"Unknown split {split!r}; use one of {SPLITS}.")
    return root


def check_like_first(
    path, image: np.ndarray, channels: int, first_path, first: np.ndarray, first_channels: int
) -> None:
    """Refuses an image of a split whose size or alpha differs from its first image's."""
    if image.shape != first.shape:
        raise DataError(
            f"{path} is {image.shape[1]}x{image.shape[0]} but {first_path} is "
            f"{first.shape[1]}x{first.shape[0]}; all images must be one size."
        )
    if channels != first_channels:
        kinds = {3: "RGB", 4: "RGBA"}
        raise DataError(
            f"{path} is {kinds[channels]} but {first_path} is {kinds[first_channels]}; a "
            "split's images must all have alpha or all lack it."
        )


def list_images(folder: pathlib.Path) -> list[pathlib.Path]:
    return list_files(folder, IMAGE_SUFFIXES)


def list_files(folder: pathlib.Path, suffixes: tuple[str, ...]) -> list[pathlib.Path]:
    try:
        return sorted(p for p in folder.iterdir() if p.suffix.lower() in suffixes)
    except OSError as e:
        reason = error_reason(e)
        raise DataError(f"Cannot list {folder} ({reason}); check its permissions.") from None
