"""A plain NeRF, written for clarity rather than speed: the yardstick of the fast path.

Training and rendering never use this module. The tests check that the optimized
train step and renderer (model.py, training/train_step.py: split matmuls, the direction term
once per ray, a polynomial sine for the encoding's octaves, exp-of-cumsum
transmittance, counting instead of searching, rays in groups) agree with it, and
the benchmark times it beside them. Each function follows the paper and its code
as directly as it can: concatenations, sin and cos, cumprod, searchsorted, the
whole batch at once. It reads the same parameters (networks.init_params) and takes
the same random draws (samplers.hierarchical.RayNoise).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from jaxnerf.config import Config
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers.hierarchical import RayNoise


def encode(x: jnp.ndarray, num_freqs: int, include_input: bool) -> jnp.ndarray:
    """[..., D] -> [..., D (include_input + 2 L)]: x, then sin(2^k x) for k < L, then cos."""
    sines = [jnp.sin(2.0**k * x) for k in range(num_freqs)]
    cosines = [jnp.cos(2.0**k * x) for k in range(num_freqs)]
    return jnp.concatenate(([x] if include_input else []) + sines + cosines, axis=-1)


def mlp(params: Any, points_enc: jnp.ndarray, viewdirs_enc: jnp.ndarray, config: Config):
    """points_enc [rays, samples, dx], viewdirs_enc [rays, dd] -> raw rgb [rays, samples,
    3] and raw density [rays, samples], with the direction concatenated per sample."""

    def dense(name: str, x: jnp.ndarray) -> jnp.ndarray:
        return x @ params[name]["kernel"] + params[name].get("bias", 0.0)

    x = points_enc
    for i in range(config.net_depth):
        x = jax.nn.relu(dense(f"trunk_{i}", x))
        if i == config.skip_layer and i < config.net_depth - 1:
            x = jnp.concatenate([points_enc, x], axis=-1)
    raw_density = dense("density", x)[..., 0]
    if config.use_viewdirs:
        feature = dense("feature", x)
        dirs = jnp.broadcast_to(viewdirs_enc[:, None, :], (*x.shape[:2], viewdirs_enc.shape[-1]))
        kernel = jnp.concatenate(
            [params["viewdirs_0"]["kernel"], params["viewdirs_0_dir"]["kernel"]], axis=0
        )
        x = jax.nn.relu(
            jnp.concatenate([feature, dirs], -1) @ kernel + params["viewdirs_0"]["bias"]
        )
        for i in range(1, config.net_depth_viewdirs):
            x = jax.nn.relu(dense(f"viewdirs_{i}", x))
    return dense("rgb", x), raw_density


def composite(rgb, density, t_vals, directions, white_background: bool):
    """Quadrature along each ray with the paper's cumprod transmittance.

    Returns (color [rays, 3], depth [rays], acc [rays], weights [rays, samples]).
    """
    deltas = jnp.diff(t_vals, axis=-1)
    deltas = jnp.concatenate([deltas, jnp.full_like(deltas[:, :1], 1e10)], axis=-1)
    deltas = deltas * jnp.linalg.norm(directions, axis=-1, keepdims=True)
    alpha = 1.0 - jnp.exp(-density * deltas)
    survive = jnp.cumprod(1.0 - alpha, axis=-1)
    transmittance = jnp.concatenate([jnp.ones_like(survive[:, :1]), survive[:, :-1]], axis=-1)
    weights = alpha * transmittance
    acc = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    if white_background:
        color = color + (1.0 - acc[:, None])
    depth = (weights * t_vals).sum(-1) / jnp.maximum(acc, 1e-10)
    return color, jnp.clip(depth, t_vals[:, 0], t_vals[:, -1]), acc, weights


def invert_cdf(bins: jnp.ndarray, weights: jnp.ndarray, u: jnp.ndarray) -> jnp.ndarray:
    """Samples at CDF values u [rays, n] of the piecewise-constant PDF with masses
    weights [rays, bins] (plus 1e-5 each) on edges bins [rays, bins + 1]."""
    pdf = (weights + 1e-5) / jnp.sum(weights + 1e-5, axis=-1, keepdims=True)
    cdf = jnp.concatenate(
        [jnp.zeros_like(pdf[:, :1]), jnp.minimum(1.0, jnp.cumsum(pdf[:, :-1], -1))], -1
    )
    cdf = jnp.concatenate([cdf, jnp.ones_like(cdf[:, :1])], -1)

    def one_ray(cdf_row, bins_row, u_row):
        above = jnp.searchsorted(cdf_row, u_row, side="right")
        lo = jnp.clip(above - 1, 0, cdf_row.shape[0] - 2)
        width = cdf_row[lo + 1] - cdf_row[lo]
        frac = jnp.where(width > 0, (u_row - cdf_row[lo]) / jnp.where(width > 0, width, 1), 0)
        return bins_row[lo] + jnp.clip(frac, 0, 1) * (bins_row[lo + 1] - bins_row[lo])

    return jax.vmap(one_ray)(cdf, bins, u)


def render(params: Any, rays: Rays, config: Config, noise: RayNoise | None = None):
    """The coarse-to-fine pass over rays [batch] (noise None: deterministic).

    Returns [(color, depth, acc, weights) of coarse, (the same) of fine].
    """
    batch = rays.origins.shape[0]
    steps = jnp.linspace(0.0, 1.0, config.num_coarse_samples)
    near, far = config.near, config.far
    if config.lindisp:
        t_vals = 1.0 / (1.0 / near * (1.0 - steps) + 1.0 / far * steps)
    else:
        t_vals = near + (far - near) * steps
    t_vals = jnp.broadcast_to(t_vals, (batch, config.num_coarse_samples))
    if noise is not None:
        mids = 0.5 * (t_vals[:, 1:] + t_vals[:, :-1])
        lower = jnp.concatenate([t_vals[:, :1], mids], -1)
        upper = jnp.concatenate([mids, t_vals[:, -1:]], -1)
        t_vals = lower + (upper - lower) * noise.coarse_jitter
    viewdirs_enc = encode(rays.viewdirs, config.num_freqs_dir, config.include_input)

    def field(net: Any, t: jnp.ndarray, density_noise: jnp.ndarray | None):
        points = rays.origins[:, None, :] + t[..., None] * rays.directions[:, None, :]
        raw_rgb, raw_density = mlp(
            net, encode(points, config.num_freqs_xyz, config.include_input), viewdirs_enc, config
        )
        if density_noise is not None:
            raw_density = raw_density + density_noise
        return composite(
            jax.nn.sigmoid(raw_rgb),
            jax.nn.relu(raw_density),
            t,
            rays.directions,
            config.white_background,
        )

    coarse = field(params["coarse"], t_vals, None if noise is None else noise.coarse_density)
    if config.num_fine_samples == 0:
        return [coarse]
    if noise is None:
        u = jnp.broadcast_to(
            jnp.linspace(0.0, 1.0, config.num_fine_samples), (batch, config.num_fine_samples)
        )
    else:
        u = noise.fine_uniform
    mids = 0.5 * (t_vals[:, 1:] + t_vals[:, :-1])
    new_t = jax.lax.stop_gradient(invert_cdf(mids, coarse[3][:, 1:-1], u))
    fine_t = jnp.sort(jnp.concatenate([t_vals, new_t], -1), -1)
    return [coarse, field(params["fine"], fine_t, None if noise is None else noise.fine_density)]


def loss(params: Any, rays: Rays, pixels: jnp.ndarray, noise: RayNoise, config: Config):
    """Sum over passes of the mean squared error against pixels [batch, 3]."""
    return sum(jnp.mean((color - pixels) ** 2) for color, *_ in render(params, rays, config, noise))


def learning_rate(step: jnp.ndarray, config: Config) -> jnp.ndarray:
    """The schedule as docs/training.md states it, written apart from training.learning_rate."""
    if config.lr_schedule == "exponential_original":
        rate = config.lr_init * 10.0 ** (-step / config.lr_decay_steps)
    else:
        fraction = jnp.minimum(step / config.max_steps, 1.0)
        rate = config.lr_init ** (1.0 - fraction) * config.lr_final**fraction
    if config.lr_warmup_steps > 0:
        angle = 0.5 * jnp.pi * jnp.minimum(step / config.lr_warmup_steps, 1.0)
        rate = rate * (config.lr_warmup_mult + (1.0 - config.lr_warmup_mult) * jnp.sin(angle))
    return rate


def optimizer(config: Config) -> optax.GradientTransformation:
    """Adam (beta1 0.9, beta2 0.999, eps --adam_eps) stepping down the schedule, built
    here rather than borrowed from training/train_step.py, so that a bug there shows. Its state has
    the layout of optax.adam's, so it continues a TrainState's."""
    return optax.chain(
        optax.scale_by_adam(b1=0.9, b2=0.999, eps=config.adam_eps),
        optax.scale_by_schedule(lambda count: -learning_rate(count, config)),
    )


def train_step(state: Any, rays: Rays, pixels: jnp.ndarray, noise: RayNoise, config: Config):
    """One Adam step on the given batch (no grouping, no guards). Returns (state, loss)."""
    value, grads = jax.value_and_grad(loss)(state.params, rays, pixels, noise, config)
    updates, opt_state = optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), value
