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
