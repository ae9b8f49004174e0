"""Built-in procedural scene written to disk in the NeRF "Blender" (nerf_synthetic) format,
or in the DeepVoxels layout (write_deepvoxels_scene) to test that reader end to end.

The images are ray-cast by jaxnerf/scenes/ray_tracer.py, which shares no code with the NeRF
model, so the scene is an independent ground truth.

Conventions follow Blender / nerf_synthetic: world up is +z, camera-to-world matrices use the
OpenGL camera frame (columns: right +x, up +y, backward +z, position), and the camera looks down
its -z axis.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import uuid

import imageio.v3 as iio
import numpy as np

from jaxnerf.scenes.ray_tracer import render_scene_image

DEFAULT_SCENE_VERSION = "v1"

# Same field of view as the nerf_synthetic "lego" scene.
CAMERA_ANGLE_X = 0.6911112070083618
CAMERA_RADIUS = 4.0
TRAIN_ELEVATION_DEG = (10.0, 60.0)
ORBIT_ELEVATION_DEG = 30.0
# Fractions of one azimuth step; different phases keep val and test views apart.
VAL_AZIMUTH_PHASE = 0.5
TEST_AZIMUTH_PHASE = 0.25
WORLD_UP = (0.0, 0.0, 1.0)
# DeepVoxels' split folders, and its camera axes: OpenCV's (x right, y down, z forward),
# OpenGL's with y and z negated.
DEEPVOXELS_SPLIT_FOLDERS = {"train": "train", "val": "validation", "test": "test"}
_OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def look_at(position: np.ndarray, target: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world pose of a camera at `position` looking at `target`, world up +z.

    position, target: [3] float; target defaults to the origin.
    Returns [4, 4] float64, rotation orthonormal with det +1.
    """
    position = np.asarray(position, dtype=np.float64)
    backward = position if target is None else position - np.asarray(target, dtype=np.float64)
    backward = backward.copy()
    backward /= np.linalg.norm(backward)
    right = np.cross(np.asarray(WORLD_UP), backward)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at is degenerate for a camera straight above or below the target")
    right /= norm
    up = np.cross(backward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, up, backward, position
    return pose


def orbit_pose(azimuth: float, elevation: float, radius: float = CAMERA_RADIUS) -> np.ndarray:
    """[4, 4] camera-to-world pose on a sphere around the origin; angles in radians."""
    position = radius * np.array(
        [
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ]
    )
    return look_at(position)


def train_poses(seed: int, count: int) -> list[np.ndarray]:
    """`count` [4, 4] poses at random azimuth and elevation uniform in TRAIN_ELEVATION_DEG."""
    rng = np.random.default_rng(seed)
    azimuths = rng.uniform(0.0, 2.0 * np.pi, size=count)
    elevations = np.deg2rad(rng.uniform(*TRAIN_ELEVATION_DEG, size=count))
    return [orbit_pose(a, e) for a, e in zip(azimuths, elevations, strict=True)]


def orbit_poses(count: int, phase: float) -> list[np.ndarray]:
    """`count` [4, 4] poses evenly spaced in azimuth at ORBIT_ELEVATION_DEG.

    phase: offset of the first view, as a fraction of one azimuth step.
    """
    elevation = np.deg2rad(ORBIT_ELEVATION_DEG)
    return [orbit_pose(2.0 * np.pi * (k + phase) / count, elevation) for k in range(count)]


def focal_from_image_size(width: int) -> float:
    """Focal length in pixels of the scene's cameras for an image `width` pixels wide."""
    return 0.5 * width / np.tan(0.5 * CAMERA_ANGLE_X)


def _to_uint8(rgba: np.ndarray) -> np.ndarray:
    out = np.round(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)
    # Pixels whose alpha rounds to 0 must have RGB 0, as in nerf_synthetic.
    out[out[..., 3] == 0] = 0
    return out


def _split_poses(
    seed: int, num_train: int, num_val: int, num_test: int
) -> dict[str, list[np.ndarray]]:
    """Each split's [4, 4] OpenGL camera-to-world poses."""
    if min(num_train, num_val, num_test) < 0:
        raise ValueError("view counts must be >= 0")
    return {
        "train": train_poses(seed, num_train),
        "val": orbit_poses(num_val, VAL_AZIMUTH_PHASE),
        "test": orbit_poses(num_test, TEST_AZIMUTH_PHASE),
    }


def write_builtin_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    image_size: int = 64,
    num_train: int = 100,
    num_val: int = 8,
    num_test: int = 16,
    backdrop: bool = False,
) -> pathlib.Path:
    """Writes the scene to `out_dir` in nerf_synthetic layout and returns `out_dir`.

    Square images of `image_size` pixels; the seed drives only the train camera draws, so the
    output is byte-identical for equal arguments. backdrop: the textured objects inside
    the textured backdrop of ray_tracer.BACKDROP_RADIUS, opaque images (a 360-degree
    capture with a background); otherwise the plain objects on a transparent background.
    """
    if image_size < 1:
        raise ValueError(f"image_size must be >= 1, got {image_size}")
    out = pathlib.Path(out_dir)
    focal = focal_from_image_size(image_size)
    splits = _split_poses(seed, num_train, num_val, num_test)
    for split, poses in splits.items():
        (out / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for i, pose in enumerate(poses):
            rgba = render_scene_image(
                pose, image_size, image_size, focal, textured=backdrop, backdrop=backdrop
            )
            iio.imwrite(out / split / f"r_{i}.png", _to_uint8(rgba), extension=".png")
            frames.append(
                {
                    "file_path": f"./{split}/r_{i}",
                    "rotation": 0.0,
                    "transform_matrix": pose.tolist(),
                }
            )
        meta = {"camera_angle_x": CAMERA_ANGLE_X, "frames": frames}
        with open(out / f"transforms_{split}.json", "w") as f:
            json.dump(meta, f, indent=4)
            f.write("\n")
    return out


def _on_white(rgba: np.ndarray) -> np.ndarray:
    """[H, W, 4] uint8 straight-alpha RGBA -> [H, W, 3] uint8 RGB composited on white."""
    unit = rgba.astype(np.float64) / 255.0
    rgb = unit[..., :3] * unit[..., 3:] + (1.0 - unit[..., 3:])
    return np.round(rgb * 255.0).astype(np.uint8)


def _matrix_text(matrix: np.ndarray) -> str:
    """Rows of numbers, one row a line; repr keeps every digit of a float64."""
    return "".join(" ".join(repr(float(v)) for v in row) + "\n" for row in matrix)


def write_deepvoxels_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    image_size: int = 64,
    num_train: int = 100,
    num_val: int = 8,
    num_test: int = 16,
) -> pathlib.Path:
    """Writes the scene in the DeepVoxels layout (the NeRF paper's Diffuse Synthetic 360).

    The cameras and renders of write_builtin_scene with the same arguments, as
    <out_dir>/{train,validation,test}/ each with intrinsics.txt (f cx cy, the grid
    barycenter, a near plane, a scale, height width), pose/NNNNNN.txt (the 4x4
    camera-to-world matrix with OpenCV camera axes, row by row) and rgb/NNNNNN.png (RGB
    composited on white, as the DeepVoxels renders are). The objects reach 1.3 from
    the origin, beyond the unit ball DeepVoxels' near/far rule (camera distance -/+ 1)
    assumes: train on it with --near=2 --far=6. Returns out_dir.
    """
    if image_size < 1:
        raise ValueError(f"image_size must be >= 1, got {image_size}")
    out = pathlib.Path(out_dir)
    focal = focal_from_image_size(image_size)
    centre = 0.5 * image_size
    intrinsics = (
        f"{float(focal)!r} {centre!r} {centre!r} 0.\n0. 0. 0.\n0.\n1.\n{image_size} {image_size}\n"
    )
    for split, poses in _split_poses(seed, num_train, num_val, num_test).items():
        folder = out / DEEPVOXELS_SPLIT_FOLDERS[split]
        for sub in ("pose", "rgb"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        (folder / "intrinsics.txt").write_text(intrinsics)
        for i, pose in enumerate(poses):
            rgba = _to_uint8(render_scene_image(pose, image_size, image_size, focal))
            iio.imwrite(folder / "rgb" / f"{i:06d}.png", _on_white(rgba), extension=".png")
            (folder / "pose" / f"{i:06d}.txt").write_text(_matrix_text(pose @ _OPENGL_TO_OPENCV))
    return out


def builtin_scene_dir(
    seed: int = 0, image_size: int = 64, cache_root: str | None = None, backdrop: bool = False
) -> pathlib.Path:
    """Returns the cached scene folder, generating it once if it is missing.

    cache_root: defaults to $JAXNERF_CACHE, else ~/.cache/jaxnerf.
    backdrop: the scene with a background (write_builtin_scene's backdrop).
    """
    if cache_root is None:
        cache_root = os.environ.get("JAXNERF_CACHE") or os.path.join("~", ".cache", "jaxnerf")
    root = pathlib.Path(cache_root).expanduser()
    kind = "backdrop_" if backdrop else ""
    final = root / f"builtin_{kind}{DEFAULT_SCENE_VERSION}_seed{seed}_size{image_size}"
    if final.is_dir():
        return final
    root.mkdir(parents=True, exist_ok=True)
    # A hidden, uniquely named sibling: a killed run leaves only this behind, never a folder
    # under the final name, and concurrent runs do not write into each other's files.
    tmp = root / f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex}"
    try:
        write_builtin_scene(tmp, seed=seed, image_size=image_size, backdrop=backdrop)
        try:
            os.rename(tmp, final)
        except OSError:
            # Renaming onto an existing non-empty folder fails: another process won the race.
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final
