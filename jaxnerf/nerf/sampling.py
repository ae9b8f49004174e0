"""Where to evaluate the field along each ray: stratified and importance samples, and
the uniform march steps of the occupancy sampler compacted into fixed budgets.

The functions take their random draws as arrays (None: the deterministic samples of
evaluation), so a batch can be processed in groups of rays with the draws of the
whole batch; samplers.hierarchical.draw_noise makes them from a key.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


def kept_rank(keep: jnp.ndarray) -> jnp.ndarray:
    """The rank of each step among the kept steps of its ray (0 for the first kept one).

    keep: [num_rays, num_steps] bool.
    Returns: [num_rays, num_steps] int32, the kept steps before and at each step, less 1.
    An associative scan, not jnp.cumsum: XLA lowers that to a reduce-window, which on
    CPUs costs num_steps additions per step (3x the time at 385 steps).
    """
    return jax.lax.associative_scan(jnp.add, keep.astype(jnp.int32), axis=-1) - 1


def stratified_samples(
    jitter: jnp.ndarray | None,
    near: float | jnp.ndarray,
    far: float | jnp.ndarray,
    num_samples: int,
    batch_size: int,
    lindisp: bool = False,
) -> jnp.ndarray:
    """Distances of stratified samples in [near, far].

    The interval is split into num_samples bins (even in depth, or in disparity with
    lindisp); in training one sample is drawn uniformly inside each bin, at
    evaluation the bin edges of the paper's code are used (first at near, last at far).

    jitter: [batch_size, num_samples] uniform draws in [0, 1), the position of each
      sample inside its bin; None: the deterministic samples.
    near, far: scalars or [batch_size, 1], the bounds of each ray.
    Returns: t_vals: [batch_size, num_samples] float32, increasing along each ray.
    """
    steps = jnp.linspace(0.0, 1.0, num_samples, dtype=jnp.float32)
    if lindisp:
        t_vals = 1.0 / (1.0 / near * (1.0 - steps) + 1.0 / far * steps)
    else:
        t_vals = near * (1.0 - steps) + far * steps
    t_vals = jnp.broadcast_to(t_vals, (batch_size, num_samples))
    if jitter is None:
        return t_vals
    mids = 0.5 * (t_vals[..., 1:] + t_vals[..., :-1])
    upper = jnp.concatenate([mids, t_vals[..., -1:]], axis=-1)
    lower = jnp.concatenate([t_vals[..., :1], mids], axis=-1)
    return lower + (upper - lower) * jitter


def sample_pdf(
    uniform: jnp.ndarray | None,
    bins: jnp.ndarray,
    weights: jnp.ndarray,
    num_samples: int,
) -> jnp.ndarray:
    """Inverse-transform samples from a piecewise-constant PDF per ray.

    bins: [batch, num_bins + 1] float32, increasing bin edges.
    weights: [batch, num_bins] float32, non-negative (unnormalised) bin masses.
    uniform: [batch, num_samples] uniform draws in [0, 1), the CDF values to invert;
      None: evenly spaced ones (deterministic).
    num_samples: samples per ray.
    Returns: [batch, num_samples] float32 samples inside [bins[0], bins[-1]], in
      increasing order of their CDF values (so sorted when deterministic).
    """
    # A small floor keeps the PDF defined (uniform) where all weights are 0.
    weights = weights + 1e-5
    pdf = weights / jnp.sum(weights, axis=-1, keepdims=True)
    cdf = jnp.minimum(1.0, jnp.cumsum(pdf[..., :-1], axis=-1))
    batch = bins.shape[0]
    cdf = jnp.concatenate([jnp.zeros((batch, 1)), cdf, jnp.ones((batch, 1))], axis=-1)
    if uniform is None:
        u = jnp.broadcast_to(jnp.linspace(0.0, 1.0, num_samples), (batch, num_samples))
    else:
        u = uniform
    # Index of the bin holding each u: count the CDF edges at or below it.
    below = u[..., :, None] >= cdf[..., None, :]
    index = jnp.clip(jnp.sum(below, axis=-1) - 1, 0, cdf.shape[-1] - 2)
    cdf_lo = jnp.take_along_axis(cdf, index, axis=-1)
    cdf_hi = jnp.take_along_axis(cdf, index + 1, axis=-1)
    bin_lo = jnp.take_along_axis(bins, index, axis=-1)
    bin_hi = jnp.take_along_axis(bins, index + 1, axis=-1)
    denom = cdf_hi - cdf_lo
    frac = jnp.where(denom > 0, (u - cdf_lo) / jnp.where(denom > 0, denom, 1.0), 0.0)
    return bin_lo + jnp.clip(frac, 0.0, 1.0) * (bin_hi - bin_lo)


def fine_samples(
    uniform: jnp.ndarray | None,
    coarse_t_vals: jnp.ndarray,
    coarse_weights: jnp.ndarray,
    num_samples: int,
) -> jnp.ndarray:
    """Hierarchical samples: importance samples from the coarse weights, merged.

    As in the paper's code, the PDF's bins are the midpoints between coarse samples
    and its masses are the weights of the interior coarse samples.

    uniform: [batch, num_samples] draws for sample_pdf, or None (deterministic).
    coarse_t_vals: [batch, num_coarse] float32, sorted coarse sample distances.
    coarse_weights: [batch, num_coarse] float32, coarse rendering weights.
    Returns: [batch, num_coarse + num_samples] float32, sorted, gradient-free.
    """
    mids = 0.5 * (coarse_t_vals[..., 1:] + coarse_t_vals[..., :-1])
    new_t = sample_pdf(uniform, mids, coarse_weights[..., 1:-1], num_samples)
    t_vals = jnp.sort(jnp.concatenate([coarse_t_vals, new_t], axis=-1), axis=-1)
    # The fine samples are positions, not a path for gradients into the coarse net.
    return jax.lax.stop_gradient(t_vals)


# The occupancy sampler: uniform march steps, the occupied ones compacted.


def march_distances(
    t_start: jnp.ndarray, step_t: jnp.ndarray, num_steps: int, jitter: jnp.ndarray | None
) -> jnp.ndarray:
    """Distances of uniform march steps along each ray: t_start + (k + u) step_t.

    t_start: [batch] float32, where each ray enters the marched interval.
    step_t: [batch] float32, the step in units of t (world step / direction length).
    jitter: [batch] uniform draws u in [0, 1) (training), or None: u = 0.5, the
      middle of each step.
    Returns: [batch, num_steps] float32, increasing.
    """
    offset = 0.5 if jitter is None else jitter[:, None]
    steps = jnp.arange(num_steps, dtype=jnp.float32)[None, :] + offset
    return t_start[:, None] + steps * step_t[:, None]


def thin_kept_steps(
    keep: jnp.ndarray, max_per_ray: int, phase: jnp.ndarray | None
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Keeps every s-th kept step of rays with more than max_per_ray of them.

    A ray with n kept steps gets the stride s = ceil(n / max_per_ray) and keeps the
    steps whose rank among its kept steps is phase * s (mod s), so at most
    max_per_ray remain. Each kept step then stands for s of them: over a uniform
    phase the expected number kept is n / s, so s steps' length per sample is the
    stratified estimate of the ray's optical depth through its occupied cells.

    keep: [num_rays, num_steps] bool.
    phase: [num_rays] uniform draws in [0, 1) (training), or None: 0.5.
    Returns: keep [num_rays, num_steps] bool (a subset of keep), and the stride
      [num_rays] int32 (1 for rays not thinned).
    """
    count = jnp.sum(keep, axis=-1, dtype=jnp.int32)
    stride = jnp.maximum(1, (count + max_per_ray - 1) // max_per_ray)
    draw = 0.5 if phase is None else phase
    offset = jnp.minimum(jnp.floor(draw * stride).astype(jnp.int32), stride - 1)
    rank = kept_rank(keep)
    chosen = keep & (rank % stride[:, None] == offset[:, None])
    return chosen, stride


class PackedSamples(NamedTuple):
    """Samples of a batch of rays packed into a fixed budget, ray after ray.

    ray_index: [budget] int32, the ray of each sample; non-decreasing, so a ray's
      samples are contiguous and in march order. An unused slot holds num_rays
      (pack_samples) or the ray of its row (first_samples_per_ray).
    step_index: [budget] int32, the march step of each sample (0 for unused slots).
    valid: [budget] bool, whether the slot holds a sample.
    ray_fits: [num_rays] bool, whether all of the ray's kept samples are in the pack.
    """

    ray_index: jnp.ndarray
    step_index: jnp.ndarray
    valid: jnp.ndarray
    ray_fits: jnp.ndarray


def pack_samples(keep: jnp.ndarray, budget: int) -> PackedSamples:
    """Packs the kept march steps of a batch into one budget, whole rays only.

    Rays are taken in order while all of their kept steps fit; a ray that does not
    fit contributes no sample (its ray_fits is False), so every packed ray is
    complete. Rays with no kept step cost nothing.

    keep: [num_rays, num_steps] bool.
    Returns: PackedSamples with `budget` slots.
    """
    num_rays, num_steps = keep.shape
    counts = jnp.sum(keep, axis=-1, dtype=jnp.int32)
    fits = jnp.cumsum(counts) <= budget
    flat = (keep & fits[:, None]).reshape(-1)
    (index,) = jnp.nonzero(flat, size=budget, fill_value=num_rays * num_steps)
    valid = index < num_rays * num_steps
    ray_index = jnp.where(valid, index // num_steps, num_rays).astype(jnp.int32)
    step_index = jnp.where(valid, index % num_steps, 0).astype(jnp.int32)
    return PackedSamples(ray_index, step_index, valid, fits)


def first_samples_per_ray(keep: jnp.ndarray, per_ray: int) -> PackedSamples:
    """The first per_ray kept march steps of every ray, as a pack of num_rays * per_ray.

    A ray with more kept steps than per_ray does not fit (ray_fits False; its first
    per_ray samples are still in the pack).

    keep: [num_rays, num_steps] bool.
    """
    num_rays, num_steps = keep.shape
    slot = kept_rank(keep)
    # Unkept steps and steps past per_ray go to column per_ray, which is dropped.
    target = jnp.where(keep & (slot < per_ray), slot, per_ray)
    rows = jnp.broadcast_to(jnp.arange(num_rays)[:, None], keep.shape)
    steps = jnp.broadcast_to(jnp.arange(num_steps, dtype=jnp.int32), keep.shape)
    table = jnp.full((num_rays, per_ray), num_steps, jnp.int32)
    table = table.at[rows, target].set(steps, mode="drop")
    valid = table < num_steps
    # Unused slots keep their row's index, so ray_index stays non-decreasing.
    ray_index = jnp.broadcast_to(jnp.arange(num_rays, dtype=jnp.int32)[:, None], table.shape)
    counts = jnp.sum(keep, axis=-1)
    return PackedSamples(
        ray_index.reshape(-1),
        jnp.where(valid, table, 0).reshape(-1),
        valid.reshape(-1),
        counts <= per_ray,
    )
