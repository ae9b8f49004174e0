"""Quadrature of the volume rendering integral along rays."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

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
    return weights_of_intervals(density, deltas)


def weights_of_intervals(density: jnp.ndarray, deltas: jnp.ndarray) -> jnp.ndarray:
    """Weights w_i = T_i (1 - exp(-sigma_i delta_i)) of consecutive intervals along each
    ray: density and world lengths deltas [batch, n] -> weights [batch, n]."""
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
    return composite(weights, rgb, t_vals, white_background, (t_vals[..., 0], t_vals[..., -1]))


def composite(
    weights: jnp.ndarray,
    rgb: jnp.ndarray,
    t_vals: jnp.ndarray,
    white_background: bool,
    t_range: tuple[jnp.ndarray, jnp.ndarray],
) -> RenderResult:
    """The render of samples with their weights [batch, n]: colour (rgb [batch, n, 3],
    on white where white_background), opacity, and the expected depth of samples at
    distances t_vals [batch, n], clipped to t_range ([batch] lowest and highest)."""
    acc = jnp.sum(weights, axis=-1)
    color = jnp.sum(weights[..., None] * rgb, axis=-2)
    if white_background:
        color = color + (1.0 - acc[..., None])
    depth = jnp.sum(weights * t_vals, axis=-1) / jnp.maximum(acc, 1e-10)
    depth = jnp.clip(depth, *t_range)
    disparity = 1.0 / jnp.maximum(depth, 1e-10)
    return RenderResult(color, depth, disparity, acc, weights)


@jax.custom_vjp
def segmented_cumsum(values: jnp.ndarray, segment_ids: jnp.ndarray) -> jnp.ndarray:
    """Inclusive cumulative sums that restart at every new segment.

    values: [n] float32.
    segment_ids: [n] int32, each segment contiguous (non-decreasing, or non-increasing).
    Returns: [n] float32; element i sums values j <= i of i's segment. A scan over
    (value, starts-a-segment) pairs: no sum crosses a segment, so a ray's transmittance
    does not lose precision to the optical depth of the rays before it.
    """
    return _segmented_scan(values, segment_ids)


def _segmented_scan(values: jnp.ndarray, segment_ids: jnp.ndarray) -> jnp.ndarray:
    starts = jnp.concatenate([jnp.ones((1,), bool), segment_ids[1:] != segment_ids[:-1]])

    def combine(left, right):
        left_sum, left_start = left
        right_sum, right_start = right
        return jnp.where(right_start, right_sum, left_sum + right_sum), left_start | right_start

    sums, _ = jax.lax.associative_scan(combine, (values, starts))
    return sums


def _segmented_cumsum_forward(values, segment_ids):
    return _segmented_scan(values, segment_ids), segment_ids


def _segmented_cumsum_backward(segment_ids, cotangent):
    # The transpose of a prefix sum within segments is the suffix sum within them: the
    # same scan over the reversed arrays. Written out, autodiff would differentiate
    # the scan's tree of slices and pads instead, which costs the occupancy train step
    # about a third of its trace and compile time.
    suffix = _segmented_scan(cotangent[::-1], segment_ids[::-1])[::-1]
    return suffix, np.zeros(segment_ids.shape, jax.dtypes.float0)


segmented_cumsum.defvjp(_segmented_cumsum_forward, _segmented_cumsum_backward)


class PackedRender(NamedTuple):
    """What packed samples composite to, per ray (before any background).

    rgb: [num_rays, 3] float32, sum of weight * colour.
    acc: [num_rays] float32, sum of the weights.
    depth_sum: [num_rays] float32, sum of weight * t.
    optical_depth: [num_rays] float32, the optical depth accumulated along each ray,
      start included (the transmittance behind the samples is exp(-optical_depth)).
    weights: [num_samples] float32, the contribution of each sample.
    """

    rgb: jnp.ndarray
    acc: jnp.ndarray
    depth_sum: jnp.ndarray
    optical_depth: jnp.ndarray
    weights: jnp.ndarray


def composite_packed(
    rgb: jnp.ndarray,
    density: jnp.ndarray,
    t_vals: jnp.ndarray,
    step_length: jnp.ndarray | float,
    ray_index: jnp.ndarray,
    valid: jnp.ndarray,
    num_rays: int,
    start_optical_depth: jnp.ndarray | None = None,
) -> PackedRender:
    """Composites samples packed ray after ray (sampling.PackedSamples).

    Each sample stands for a segment of step_length world units around it (the
    midpoint rule of uniform march steps); skipped steps have density 0, so this is
    the dense quadrature of the ray with empty space left out.

    rgb: [num_samples, 3] float32, colour of each sample.
    density: [num_samples] float32, sigma of each sample.
    t_vals: [num_samples] float32, distance of each sample along its ray.
    step_length: scalar or [num_samples] float32, world length of each sample's segment.
    ray_index: [num_samples] int32, non-decreasing; num_rays marks an unused slot.
    valid: [num_samples] bool; invalid slots contribute nothing.
    start_optical_depth: [num_rays] float32 optical depth in front of the samples
      (rendering in rounds), or None (zero).
    Returns: PackedRender.
    """
    optical = jnp.where(valid, density * step_length, 0.0)
    before = segmented_cumsum(optical, ray_index) - optical
    if start_optical_depth is not None:
        start = jnp.concatenate([start_optical_depth, jnp.zeros((1,), jnp.float32)])
        before = before + start[ray_index]
    weights = jnp.where(valid, jnp.exp(-before) * (1.0 - jnp.exp(-optical)), 0.0)

    def per_ray(x: jnp.ndarray) -> jnp.ndarray:
        return jax.ops.segment_sum(x, ray_index, num_rays + 1, indices_are_sorted=True)[:num_rays]

    optical_depth = per_ray(optical)
    if start_optical_depth is not None:
        optical_depth = optical_depth + start_optical_depth
    return PackedRender(
        rgb=per_ray(weights[:, None] * rgb),
        acc=per_ray(weights),
        depth_sum=per_ray(weights * t_vals),
        optical_depth=optical_depth,
        weights=weights,
    )
