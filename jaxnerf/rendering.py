"""Quadrature of the volume rendering integral along rays."""

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Stands in for the infinite length of the last interval: it is opaque if dense.
_FAR_INTERVAL = 1e10


class RenderResult(NamedTuple):
    """What a batch of rays renders to.

    rgb: [batch, 3] float32, composited colour.
    depth: [batch] float32, expected distance along the ray given that it hits
      something (weights normalised by acc), clipped to the sampled range.
    disparity: [batch] float32, 1 / depth.
    acc: [batch] float32, accumulated opacity (sum of the weights) in [0, 1].
    weights: [batch, num_samples] float32, the contribution of each sample.
    """

    rgb: jnp.ndarray
    depth: jnp.ndarray
    disparity: jnp.ndarray
    acc: jnp.ndarray
    weights: jnp.ndarray


def density_from_raw(raw_density: jnp.ndarray, noise: jnp.ndarray | None = None) -> jnp.ndarray:
    """ReLU density, with the paper's optional Gaussian noise on the raw output.

    raw_density: [...] float32, the network's pre-activation density.
    noise: None, or [...] float32 noise added first (in training, the paper's
      regulariser against floaters: std times standard normal draws).
    Returns: [...] float32, non-negative density sigma.
    """
    if noise is not None:
        raw_density = raw_density + noise
    return jax.nn.relu(raw_density)


def compute_weights(
    density: jnp.ndarray, t_vals: jnp.ndarray, directions: jnp.ndarray
) -> jnp.ndarray:
    """Weights w_i = T_i (1 - exp(-sigma_i delta_i)) of each sample.

    density: [batch, num_samples] float32, sigma at each sample.
    t_vals: [batch, num_samples] float32, sorted sample distances (in units of the
      ray direction's length).
    directions: [batch, 3] float32, ray directions (their length turns t into
      world distance).
    Returns: [batch, num_samples] float32 weights.
    """
    deltas = jnp.concatenate(
        [t_vals[..., 1:] - t_vals[..., :-1], jnp.full_like(t_vals[..., :1], _FAR_INTERVAL)],
        axis=-1,
    )
    deltas = deltas * jnp.linalg.norm(directions[..., None, :], axis=-1)
    optical_depth = density * deltas
    alpha = 1.0 - jnp.exp(-optical_depth)
    # T_i = exp(-sum_{j<i} sigma_j delta_j): an exclusive cumulative sum, equal to the
    # paper's cumprod(1 - alpha) but without its 1e-10 fudge and underflow.
    transmittance = jnp.exp(
        -jnp.concatenate(
            [jnp.zeros_like(optical_depth[..., :1]), jnp.cumsum(optical_depth[..., :-1], axis=-1)],
            axis=-1,
        )
    )
    return alpha * transmittance


def volume_render(
    rgb: jnp.ndarray,
    density: jnp.ndarray,
    t_vals: jnp.ndarray,
    directions: jnp.ndarray,
    white_background: bool,
) -> RenderResult:
    """Composites samples along each ray.

    rgb: [batch, num_samples, 3] float32, colour at each sample.
    density: [batch, num_samples] float32, sigma at each sample.
    t_vals: [batch, num_samples] float32, sorted sample distances.
    directions: [batch, 3] float32, ray directions.
    white_background: what is not covered (1 - acc) shows white instead of black.
    """
    weights = compute_weights(density, t_vals, directions)
    acc = jnp.sum(weights, axis=-1)
    color = jnp.sum(weights[..., None] * rgb, axis=-2)
    if white_background:
        color = color + (1.0 - acc[..., None])
    depth = jnp.sum(weights * t_vals, axis=-1) / jnp.maximum(acc, 1e-10)
    depth = jnp.clip(depth, t_vals[..., 0], t_vals[..., -1])
    disparity = 1.0 / jnp.maximum(depth, 1e-10)
    return RenderResult(color, depth, disparity, acc, weights)
