"""Camera rays of a pinhole camera, in the Blender/OpenGL convention.

The camera looks down its -z axis with +y up and +x right; a camera-to-world matrix
holds those axes as its first three columns and the camera position as the fourth.
"""

from typing import NamedTuple

import jax.numpy as jnp


class Rays(NamedTuple):
    """A batch of rays; any leading shape [...].

    origins: [..., 3] float32, ray origins in world space.
    directions: [..., 3] float32, ray directions in world space (camera z = -1,
      not unit length, so distances along them are depths).
    viewdirs: [..., 3] float32, unit-length directions.
    """

    origins: jnp.ndarray
    directions: jnp.ndarray
    viewdirs: jnp.ndarray


def camera_directions(
    height: int, width: int, focal: float, pixel_centers: bool = False
) -> jnp.ndarray:
    """Camera-space directions through each pixel.

    height, width: image size in pixels.
    focal: focal length in pixels.
    pixel_centers: offset by half a pixel so rays pass through pixel centres; off
      by default, as in the paper's code (rays through the pixels' top-left corners).
    Returns: [height, width, 3] float32, directions with z = -1.
    """
    offset = 0.5 if pixel_centers else 0.0
    cols, rows = jnp.meshgrid(
        jnp.arange(width, dtype=jnp.float32) + offset,
        jnp.arange(height, dtype=jnp.float32) + offset,
        indexing="xy",
    )
    return jnp.stack(
        [(cols - 0.5 * width) / focal, -(rows - 0.5 * height) / focal, -jnp.ones_like(cols)],
        axis=-1,
    )


def generate_rays(
    height: int,
    width: int,
    focal: float,
    camera_to_world: jnp.ndarray,
    pixel_centers: bool = False,
) -> Rays:
    """World-space rays for every pixel of one image.

    camera_to_world: [3, 4] or [4, 4] float, the camera's pose.
    Returns: Rays with leading shape [height, width].
    """
    cam_dirs = camera_directions(height, width, focal, pixel_centers)
    rotation = camera_to_world[:3, :3]
    directions = cam_dirs @ rotation.T
    origins = jnp.broadcast_to(camera_to_world[:3, 3], directions.shape)
    return Rays(origins, directions, unit_vectors(directions))


def unit_vectors(vectors: jnp.ndarray) -> jnp.ndarray:
    """[..., 3] -> [..., 3], each vector scaled to length 1."""
    return vectors / jnp.linalg.norm(vectors, axis=-1, keepdims=True)
