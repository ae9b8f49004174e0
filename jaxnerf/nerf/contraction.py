"""Scene contraction (mip-NeRF 360, Barron et al. 2022, eq. 10): all of space into a
ball of radius 2, so that a field of bounded size holds a background at any distance.

    contract(x) = x                      for |x| <= 1
                  (2 - 1 / |x|) x / |x|  for |x| > 1

applied to points scaled by 1 / radius: the ball of `radius` keeps its shape (the
object), and everything beyond it, to infinity, is squeezed into the shell between 1
and 2, each doubling of distance taking half of what is left.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxnerf.config import Config

# The contracted ball's radius: every contracted point lies within it.
CONTRACTED_RADIUS = 2.0


def contract(points: jnp.ndarray, radius: float) -> jnp.ndarray:
    """points [..., 3] float32 (world) -> [..., 3] float32 within the ball of radius 2.

    radius: the world radius left as it is (mapped to the unit ball).
    """
    x = points / radius
    norm_sq = jnp.sum(x * x, axis=-1, keepdims=True)
    # The gradient of |x| at 0 is undefined: inside the unit ball the norm is unused.
    norm = jnp.sqrt(jnp.maximum(norm_sq, 1.0))
    return jnp.where(norm_sq <= 1.0, x, (2.0 - 1.0 / norm) * x / norm)


def uncontract(contracted: jnp.ndarray, radius: float) -> jnp.ndarray:
    """The inverse of contract: points [..., 3] within the ball of radius 2 -> world.

    Inside the unit ball y -> radius y; in the shell, |x| = 1 / (2 - |y|), so
    x = radius y / (|y| (2 - |y|)). Points at or beyond radius 2 (no world point
    contracts there) are kept at a norm of 2 - 1e-6, about 10^6 radii out.
    """
    norm = jnp.sqrt(jnp.maximum(jnp.sum(contracted * contracted, axis=-1, keepdims=True), 1.0))
    shell = jnp.minimum(norm, CONTRACTED_RADIUS - 1e-6)
    world = contracted / norm / (CONTRACTED_RADIUS - shell)
    return radius * jnp.where(norm <= 1.0, contracted, world)


def spacing_to_t(s: jnp.ndarray, config: Config) -> jnp.ndarray:
    """Distances along the ray of normalised positions s [...] in [0, 1].

    Without a background (background_far 0): near + s (far - near). With one: the
    first half of s covers [near, far] linearly, the second (far, background_far]
    linearly in disparity (1 / t).
    """
    near, far, back = config.near, config.far, config.background_far
    if back <= 0:
        return near + s * (far - near)
    linear = near + 2.0 * s * (far - near)
    u = jnp.clip(2.0 * s - 1.0, 0.0, 1.0)
    disparity = 1.0 / ((1.0 - u) / far + u / back)
    return jnp.where(s < 0.5, linear, disparity)
