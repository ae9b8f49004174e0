"""The paper's sampler: stratified samples through a coarse network, then importance
samples from its weights through a fine one (Sec. 5.2), every ray the same count."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxnerf.config import Config
from jaxnerf.nerf import networks, sampling, volume_rendering
from jaxnerf.nerf.networks import Params, make_mlp, point_inputs, viewdir_inputs
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers import hierarchical_options
from jaxnerf.nerf.samplers.base import (
    Draws,
    Group,
    Sampler,
    opacity_statistics,
    opacity_sums,
    render_in_groups,
)


class RayNoise(NamedTuple):
    """The random draws of one training forward pass over a batch of rays.

    coarse_jitter: [batch, num_coarse] uniform in [0, 1), sample positions inside
      the stratified bins.
    fine_uniform: [batch, num_fine] uniform in [0, 1), the CDF values of the
      importance samples (None without a fine network).
    coarse_density: [batch, num_coarse] noise on the coarse raw density (None when
      density_noise is 0).
    fine_density: [batch, num_coarse + num_fine] noise on the fine raw density.

    Drawing them for the whole batch up front makes a step's randomness independent
    of how its rays are grouped.
    """

    coarse_jitter: jnp.ndarray
    fine_uniform: jnp.ndarray | None
    coarse_density: jnp.ndarray | None
    fine_density: jnp.ndarray | None


def draw_noise(key: jax.Array, batch: int, config: Config) -> RayNoise:
    """The draws of a randomized forward pass over `batch` rays, from one key."""
    jitter_key, coarse_key, fine_key, fine_density_key = jax.random.split(key, 4)
    num_coarse, num_fine = config.num_coarse_samples, config.num_fine_samples
    noisy = config.density_noise > 0

    def normal(k: jax.Array, n: int) -> jnp.ndarray:
        return config.density_noise * jax.random.normal(k, (batch, n))

    has_fine = num_fine > 0
    return RayNoise(
        coarse_jitter=jax.random.uniform(jitter_key, (batch, num_coarse)),
        fine_uniform=jax.random.uniform(fine_key, (batch, num_fine)) if has_fine else None,
        coarse_density=normal(coarse_key, num_coarse) if noisy else None,
        fine_density=normal(fine_density_key, num_coarse + num_fine)
        if noisy and has_fine
        else None,
    )


def _evaluate_field(
    mlp: networks.NerfMLP | networks.HashMLP,
    params: Params,
    rays: Rays,
    t_vals: jnp.ndarray,
    density_noise: jnp.ndarray | None,
    config: Config,
) -> volume_rendering.RenderResult:
    points = rays.origins[:, None, :] + t_vals[..., None] * rays.directions[:, None, :]
    points_enc = point_inputs(points, config)
    viewdirs_enc = None
    if config.use_viewdirs:
        viewdirs_enc = viewdir_inputs(rays.viewdirs, config)
    raw_rgb, raw_density = mlp.apply({"params": params}, points_enc, viewdirs_enc)
    density = volume_rendering.density_from_raw(raw_density, density_noise)
    return volume_rendering.volume_render(
        jax.nn.sigmoid(raw_rgb), density, t_vals, rays.directions, config.white_background
    )


def render_rays(
    params: Params, rays: Rays, config: Config, noise: RayNoise | None = None
) -> list[volume_rendering.RenderResult]:
    """The coarse-to-fine forward pass of NeRF for a batch of rays.

    params: {"coarse": ..., "fine": ...} (HIERARCHICAL.init_params).
    rays: Rays with leading shape [batch].
    noise: the draws of a training pass (draw_noise); None: the deterministic
      samples of evaluation, without density noise.
    Returns: [coarse result] or [coarse result, fine result].
    """
    mlp = make_mlp(config)
    batch = rays.origins.shape[0]
    noise = noise or RayNoise(None, None, None, None)
    t_vals = sampling.stratified_samples(
        noise.coarse_jitter, config.near, config.far, config.num_coarse_samples, batch,
        config.lindisp,
    )  # fmt: skip
    coarse = _evaluate_field(mlp, params["coarse"], rays, t_vals, noise.coarse_density, config)
    if config.num_fine_samples == 0:
        return [coarse]
    fine_t_vals = sampling.fine_samples(
        noise.fine_uniform, t_vals, coarse.weights, config.num_fine_samples
    )
    fine = _evaluate_field(mlp, params["fine"], rays, fine_t_vals, noise.fine_density, config)
    return [coarse, fine]


class Hierarchical(Sampler):
    kind = hierarchical_options.KIND
    sums = ("loss", "sq_coarse", "sq_fine", "acc_sum", "acc_min", "acc_max")

    def network_names(self, config: Config) -> tuple[str, ...]:
        return ("coarse", "fine") if config.num_fine_samples > 0 else ("coarse",)

    def scene_network(self, config: Config) -> str:
        return self.network_names(config)[-1]  # The fine network, where there is one.

    def sizing_samples_per_ray(self, config: Config) -> int:
        return config.num_coarse_samples + config.num_fine_samples

    def _evaluations(self, config: Config) -> int:
        """The coarse network at its samples, then (with a fine pass) the fine network
        at the coarse and the fine samples merged (sampling.fine_samples)."""
        if config.num_fine_samples == 0:
            return config.num_coarse_samples
        return 2 * config.num_coarse_samples + config.num_fine_samples

    def evaluations_per_ray(self, image: dict[str, np.ndarray], config: Config) -> np.ndarray:
        return np.full(image["acc"].shape, self._evaluations(config), np.int32)

    def step_evaluations_per_ray(self, stats: dict, config: Config) -> float:
        return float(self._evaluations(config))

    def draws(
        self, key: jax.Array, batch: int, num_groups: int, config: Config, step: jax.Array
    ) -> Draws:
        """Per ray: the density noise of each pass (RayNoise)."""
        return Draws(draw_noise(key, batch, config), None)

    def group_loss(
        self, params: Params, state: Any, group: Group, config: Config, batch: int
    ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
        """The group's share of the batch loss (the sum of the coarse and fine MSE)."""
        results = render_rays(params, group.rays, config, group.per_ray)
        squared_errors = [jnp.sum((result.rgb - group.pixels) ** 2) for result in results]
        loss = sum(squared_errors) / (3 * batch)
        return loss, {
            "loss": loss,
            "sq_coarse": squared_errors[0],
            "sq_fine": squared_errors[-1],
            **opacity_sums(results[-1].acc),
        }

    def finish(self, sums: dict, grads: Params, batch: int) -> tuple:
        stats = {
            "mse_coarse": sums["sq_coarse"] / (3 * batch),
            "mse": sums["sq_fine"] / (3 * batch),
            **opacity_statistics(sums, batch),
        }
        return sums["loss"], stats, grads

    def render_chunk(
        self, params: Params, state: Any, rays: Rays, config: Config, mesh: Mesh | None
    ) -> dict[str, jnp.ndarray]:
        def render_group(group_rays: Rays) -> dict[str, jnp.ndarray]:
            result = render_rays(params, group_rays, config)[-1]
            return {"rgb": result.rgb, "depth": result.depth, "disparity": result.disparity,
                    "acc": result.acc}  # fmt: skip

        return render_in_groups(self, render_group, rays, config, mesh)


HIERARCHICAL = Hierarchical()
