"""The live viewer's cameras: a browser camera as our camera-to-world matrix and rays.

viser reports a camera as its position, an orientation quaternion (w, x, y, z) and a
vertical field of view, in the OpenCV convention: the rotation's columns are the
camera's right (+x), down (+y) and viewing (+z) directions in the world. Ours
(jaxnerf/nerf/rays.py) is OpenGL's: right +x, up +y, looking down -z. The two rotations
differ by the sign of their second and third columns; positions are the same.

Pure functions (numpy, and jaxnerf.nerf.rays for the rays); jaxnerf/viewer/live_view.py serves them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxnerf.config import Config
from jaxnerf.nerf import rays as rays_lib

# Right-multiplying a rotation by this flips its y and z columns: OpenGL <-> OpenCV.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


class ViewCamera(NamedTuple):
    """A viewer camera, as viser reports it.

    position: [3] float, the camera centre in world space.
    wxyz: [4] float, unit quaternion of the camera-to-world rotation (OpenCV axes).
    fov: vertical field of view, radians.
    aspect: width / height of the browser's canvas.
    """

    position: np.ndarray
    wxyz: np.ndarray
    fov: float
    aspect: float


class Intrinsics(NamedTuple):
    """A pinhole camera's size and focal length, in pixels (the training images')."""

    height: int
    width: int
    focal: float


def rotation_from_quaternion(wxyz: np.ndarray) -> np.ndarray:
    """[4] (w, x, y, z), any length but 0 -> [3, 3] rotation matrix."""
    w, x, y, z = np.asarray(wxyz, np.float64) / np.linalg.norm(wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quaternion_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """[3, 3] rotation matrix -> [4] unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: the largest of the four squared components is taken from the
    diagonal and the others from the off-diagonal sums, so no division is by a small
    number whatever the rotation.
    """
    m = np.asarray(rotation, np.float64)
    trace = np.trace(m)
    candidates = [trace, m[0, 0], m[1, 1], m[2, 2]]
    largest = int(np.argmax(candidates))
    if largest == 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = largest - 1
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.array(q)
    return q if q[0] >= 0 else -q


def camera_to_world(camera: ViewCamera) -> np.ndarray:
    """The viewer camera's pose as [4, 4] float64 camera-to-world (OpenGL axes)."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_from_quaternion(camera.wxyz) @ _FLIP_YZ
    pose[:3, 3] = camera.position
    return pose


def view_camera(pose: np.ndarray, fov: float, aspect: float) -> ViewCamera:
    """The inverse of camera_to_world: a [3, 4] or [4, 4] pose (OpenGL axes) as viser's."""
    pose = np.asarray(pose, np.float64)
    wxyz = quaternion_from_rotation(pose[:3, :3] @ _FLIP_YZ)
    return ViewCamera(pose[:3, 3].copy(), wxyz, float(fov), float(aspect))


def focal_from_fov(fov: float, height: int) -> float:
    """Focal length in pixels of an image `height` pixels tall with vertical fov (rad)."""
    return 0.5 * height / math.tan(0.5 * fov)


def fov_from_focal(focal: float, height: int) -> float:
    """Vertical field of view (radians) of an image `height` pixels tall."""
    return 2.0 * math.atan(0.5 * height / focal)


def frame_size(rows: int, aspect: float) -> tuple[int, int]:
    """(height, width) of a frame `rows` pixels tall at the canvas's aspect (width/height)."""
    return rows, max(1, round(rows * aspect))


def frame_rays(
    camera: ViewCamera, rows: int, config: Config, training: Intrinsics
) -> rays_lib.Rays:
    """The rays of a frame `rows` pixels tall seen by the viewer camera, as the model
    sees them.

    For NDC runs the rays are warped with the training cameras' intrinsics, whatever
    the frame's: NDC is a fixed map of the world defined by them (the space the network
    was trained in), not a property of the camera looking at it.
    Returns: Rays with leading shape frame_size(rows, camera.aspect).
    """
    height, width = frame_size(rows, camera.aspect)
    pose = camera_to_world(camera).astype(np.float32)
    focal = np.float32(focal_from_fov(camera.fov, height))
    # NDC is a fixed map of the world, the training cameras' (the docstring).
    ndc_size = (training.height, training.width) if config.use_ndc else None
    return rays_lib.camera_rays(
        height, width, focal, pose, config.pixel_centers, ndc_size, np.float32(training.focal)
    )


def scene_up(camera_to_worlds: np.ndarray) -> np.ndarray:
    """[N, 4, 4] training poses -> [3] unit vector, the mean of the cameras' up axes
    (+z for the Blender scenes, +y for recentred LLFF captures)."""
    up = np.mean(np.asarray(camera_to_worlds, np.float64)[:, :3, 1], axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-6 else np.array([0.0, 0.0, 1.0])


def frustum_scale(camera_to_worlds: np.ndarray) -> float:
    """A size for drawing the training cameras: a quarter of the median distance from a
    camera to its nearest neighbour, so that neighbours' frustums do not overlap (a
    tenth of the cameras' spread for a single camera; at least 1e-3)."""
    positions = np.asarray(camera_to_worlds, np.float64)[:, :3, 3]
    if len(positions) < 2:
        return 0.1
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    return max(float(np.median(gaps.min(axis=1))) / 4.0, 1e-3)


def orbit_distance(pose: np.ndarray, bounds: np.ndarray | None) -> float:
    """How far in front of a training camera the viewer's orbit centre goes: to the
    point of its axis nearest the world origin (where 360-degree captures look), or,
    when that is not in front (recentred forward-facing captures), to the mean near
    bound of the split (bounds [N, 2]; 1 without bounds)."""
    pose = np.asarray(pose, np.float64)
    along = float(-pose[:3, 3] @ -pose[:3, 2])
    if along > 1e-3:
        return along
    return float(np.mean(bounds[:, 0])) if bounds is not None else 1.0
