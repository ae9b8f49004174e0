"""Camera rays of a pinhole camera, in the Blender/OpenGL convention.

The camera looks down its -z axis with +y up and +x right; a camera-to-world matrix
holds those axes as its first three columns and the camera position as the fourth.
"""

import functools
from typing import NamedTuple

import jax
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


def ndc_rays(rays: Rays, height: int, width: int, focal: float, near: float = 1.0) -> Rays:
    """Warps rays of a forward-facing camera into normalized device coordinates.

    The paper's NDC (its appendix C): origins are first moved along each ray to the
    plane z = -near, then the frustum in front of the camera is mapped onto
    [-1, 1]^3, so that the world's z in (-near, -inf) becomes NDC z in (-1, 1) and
    sampling t in [0, 1] in NDC is linear in disparity. The camera looks down -z of
    the (recentred) world; view directions stay the world ones.

    rays: Rays with leading shape [...], in the recentred world frame.
    height, width, focal: the camera's intrinsics, in pixels.
    near: depth of the near plane in world units.
    Returns: Rays whose origins and directions are in NDC (t = 0 at the near plane,
      t = 1 at infinity); viewdirs unchanged.
    """
    origins, directions = rays.origins, rays.directions
    t = -(near + origins[..., 2]) / directions[..., 2]
    origins = origins + t[..., None] * directions
    ox, oy, oz = origins[..., 0], origins[..., 1], origins[..., 2]
    dx, dy, dz = directions[..., 0], directions[..., 1], directions[..., 2]
    scale_x = -2.0 * focal / width
    scale_y = -2.0 * focal / height
    ndc_origins = jnp.stack([scale_x * ox / oz, scale_y * oy / oz, 1.0 + 2.0 * near / oz], -1)
    ndc_directions = jnp.stack(
        [scale_x * (dx / dz - ox / oz), scale_y * (dy / dz - oy / oz), -2.0 * near / oz], -1
    )
    return Rays(ndc_origins, ndc_directions, rays.viewdirs)


# One program per image size: run op by op, ray generation and the NDC warp compile a
# dozen small programs for each new size (seconds on a CPU), far slower than one.
@functools.partial(jax.jit, static_argnums=(0, 1, 4, 5))
def camera_rays(
    height: int,
    width: int,
    focal: float,
    camera_to_world: jnp.ndarray,
    pixel_centers: bool,
    ndc_size: tuple[int, int] | None,
    ndc_focal: float | None = None,
) -> Rays:
    """The rays of one camera as the model sees them: generate_rays, then for NDC runs
    ndc_rays with the intrinsics NDC was defined by (ndc_size (height, width) and
    ndc_focal: the training cameras', whatever the camera's own; None: world rays).
    Returns: Rays with leading shape [height, width]."""
    rays = generate_rays(height, width, focal, camera_to_world, pixel_centers)
    if ndc_size is None:
        return rays
    return ndc_rays(rays, *ndc_size, ndc_focal)
