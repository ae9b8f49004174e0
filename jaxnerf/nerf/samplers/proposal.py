"""The proposal sampler (mip-NeRF 360, Barron et al. 2022; nerfstudio's nerfacto): one or
two small proposal density networks place the samples of the final network.

Along each ray the samples live in a normalised coordinate s in [0, 1] (contraction.spacing_to_t):
linear in distance over [near, far] and, with --background_far, linear in disparity
beyond it, so that a background at any distance is sampled. The first proposal network
is evaluated on evenly spaced intervals of s (jittered in training); its weights are a
histogram over s, from which the next intervals are drawn by inverse transform
(sampling.sample_pdf), and so on to the final network's intervals. The proposal
networks learn from the interlevel loss alone (their histogram must bound the final
network's weights on every interval), the final network from the photometric loss
(and, optionally, the distortion loss). Every shape is static.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from jaxnerf.config import Config
from jaxnerf.nerf import contraction, grouping, hash_encoding, networks, sampling, volume_rendering
from jaxnerf.nerf.networks import Params, make_mlp, viewdir_inputs
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers import proposal_options
from jaxnerf.nerf.samplers.base import (
    Draws,
    Group,
    Sampler,
    Statistic,
    on_background,
    opacity_statistics,
    opacity_sums,
    render_in_groups,
)

# The proposal networks' hash encodings (nerfacto's proposal fields): 5 levels of 2
# features, tables of 2^14 rows, 16 to PROPOSAL_FINEST[level] cells a side, and one
# ReLU layer of 16.
PROPOSAL_LEVELS = 5
PROPOSAL_LOG2_TABLE = 14
PROPOSAL_FINEST = (128, 256)
PROPOSAL_WIDTH = 16
# Keeps the interlevel loss finite where the final weight is 0.
_EPS = 1e-7
# nerfacto's slope of the annealing (anneal_exponent).
ANNEAL_SLOPE = 10.0


def _points(rays: Rays, t: jnp.ndarray) -> jnp.ndarray:
    """Points [batch, n, 3] at distances t [batch, n] along the rays."""
    return rays.origins[:, None, :] + t[..., None] * rays.directions[:, None, :]


def _proposal_points(rays: Rays, t: jnp.ndarray, config: Config) -> jnp.ndarray:
    """What a proposal network takes: the points, contracted when the config says (the
    final network's inputs are networks.point_inputs, which contracts them too)."""
    points = _points(rays, t)
    if config.scene_contraction:
        points = contraction.contract(points, config.contraction_radius)
    return points


def interval_weights(density: jnp.ndarray, t_edges: jnp.ndarray, rays: Rays) -> jnp.ndarray:
    """w_i = T_i (1 - exp(-sigma_i delta_i)) of intervals [batch, n] between edges
    [batch, n + 1] (distances), with densities [batch, n]."""
    deltas = (t_edges[:, 1:] - t_edges[:, :-1]) * jnp.linalg.norm(rays.directions, axis=-1)[:, None]
    return volume_rendering.weights_of_intervals(density, deltas)


def interlevel_loss(
    s_edges: jnp.ndarray, weights: jnp.ndarray, proposal_edges: jnp.ndarray,
    proposal_weights: jnp.ndarray,
) -> jnp.ndarray:  # fmt: skip
    """mip-NeRF 360's interlevel loss per ray [batch]: on each final interval, how far
    its weight exceeds the proposal's mass on the intervals that overlap it,
    sum_i max(0, w_i - bound_i)^2 / w_i (the final weights held constant).

    s_edges [batch, n + 1], weights [batch, n]: the final network's; proposal_edges
    [batch, m + 1], proposal_weights [batch, m]: a proposal's, on the same s axis.
    """
    weights = jax.lax.stop_gradient(weights)
    mass = jnp.concatenate(
        [jnp.zeros_like(proposal_weights[:, :1]), jnp.cumsum(proposal_weights, axis=-1)], -1
    )
    search = jax.vmap(jnp.searchsorted, in_axes=(0, 0, None))
    last = proposal_edges.shape[-1] - 1
    # Proposal intervals j overlapping [s_i, s_i+1]: from the one holding s_i to the one
    # holding s_i+1.
    lo = jnp.clip(search(proposal_edges, s_edges[:, :-1], "right") - 1, 0, last)
    hi = jnp.clip(search(proposal_edges, s_edges[:, 1:], "left"), 0, last)
    bound = jnp.take_along_axis(mass, hi, -1) - jnp.take_along_axis(mass, lo, -1)
    return jnp.sum(jnp.maximum(0.0, weights - bound) ** 2 / (weights + _EPS), axis=-1)


def distortion_loss(s_edges: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """mip-NeRF 360's distortion loss per ray [batch], in linear time:
    sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (s_i+1 - s_i), m the intervals' midpoints."""
    mids = 0.5 * (s_edges[:, 1:] + s_edges[:, :-1])
    widths = s_edges[:, 1:] - s_edges[:, :-1]
    before = jnp.cumsum(weights, axis=-1) - weights
    before_mid = jnp.cumsum(weights * mids, axis=-1) - weights * mids
    pairs = 2.0 * jnp.sum(weights * (mids * before - before_mid), axis=-1)
    return pairs + jnp.sum(weights**2 * widths, axis=-1) / 3.0


def _proposal_mlp(level: int, config: Config) -> networks.DensityMLP:
    """Proposal network `level` over the scene's box (config.grid_bounds: [-2, 2]^3 with
    scene contraction)."""
    grid = hash_encoding.make_grid(
        PROPOSAL_LEVELS, 2, PROPOSAL_LOG2_TABLE, 16, PROPOSAL_FINEST[level], config.grid_bounds
    )
    return networks.DensityMLP(grid, PROPOSAL_WIDTH)


def _uniforms(key: jax.Array, batch: int, config: Config) -> tuple:
    """(jitter [batch], (CDF values [batch, n_l + 1] for each resampling)); stratified."""
    keys = jax.random.split(key, config.proposal_levels + 1)
    jitter = jax.random.uniform(keys[0], (batch,))
    counts = [config.proposal_samples] * (config.proposal_levels - 1) + [config.final_samples]
    uniforms = []
    for k, n in zip(keys[1:], counts, strict=True):
        u = (jnp.arange(n + 1) + jax.random.uniform(k, (batch, n + 1))) / (n + 1)
        uniforms.append(u)
    return jitter, tuple(uniforms)


def _first_edges(batch: int, jitter: jnp.ndarray | None, count: int) -> jnp.ndarray:
    """[batch, count + 1] evenly spaced s edges, the inner ones shifted by one jitter a ray."""
    edges = jnp.broadcast_to(jnp.linspace(0.0, 1.0, count + 1), (batch, count + 1))
    if jitter is None:
        return edges
    inner = edges[:, 1:-1] + (jitter[:, None] - 0.5) / count
    return jnp.concatenate([edges[:, :1], inner, edges[:, -1:]], axis=-1)


def anneal_exponent(step: jax.Array, config: Config) -> jax.Array:
    """nerfacto's annealing of the proposal histograms: the power the weights are raised
    to before resampling, b x / ((b - 1) x + 1) of the fraction x = step /
    --proposal_anneal_steps (at most 1), b = ANNEAL_SLOPE: 0 at the first step (a
    uniform histogram: the final samples spread along the whole ray), near 1 by a
    third of the way, 1 after."""
    x = jnp.clip(step.astype(jnp.float32) / config.proposal_anneal_steps, 0.0, 1.0)
    return ANNEAL_SLOPE * x / ((ANNEAL_SLOPE - 1.0) * x + 1.0)


def forward(
    params: Params, rays: Rays, config: Config, draws: tuple | None = None,
    anneal: jax.Array | None = None,
) -> tuple[list, dict[str, jnp.ndarray]]:  # fmt: skip
    """The proposal levels, then the final network, over rays [batch].

    draws: _uniforms' (training); None: the deterministic intervals of evaluation.
    anneal: None, or the exponent (scalar) the proposal weights are raised to before
      each resampling (anneal_exponent; training with --proposal_anneal_steps).
    Returns: ([(s_edges, weights) of each proposal], the final pass: {"s_edges",
      "weights", "rgb" [batch, 3], "acc", "depth", "disparity" [batch]}).
    """
    batch = rays.origins.shape[0]
    jitter, uniforms = draws if draws is not None else (None, (None,) * config.proposal_levels)
    s_edges = _first_edges(batch, jitter, config.proposal_samples)
    proposals = []
    for level in range(config.proposal_levels):
        t_edges = contraction.spacing_to_t(s_edges, config)
        mids = 0.5 * (t_edges[:, 1:] + t_edges[:, :-1])
        raw = _proposal_mlp(level, config).apply(
            {"params": params[f"proposal_{level}"]}, _proposal_points(rays, mids, config)
        )
        weights = interval_weights(jax.nn.relu(raw), t_edges, rays)
        proposals.append((s_edges, weights))
        last = level == config.proposal_levels - 1
        count = config.final_samples if last else config.proposal_samples
        # sample_pdf passes no gradient to the histogram: the samples' places are fixed.
        held = jax.lax.stop_gradient(weights)
        if anneal is not None:
            held = held**anneal
        s_edges = sampling.sample_pdf(uniforms[level], s_edges, held, count + 1)
        s_edges = jax.lax.stop_gradient(jnp.sort(s_edges, axis=-1))
    t_edges = contraction.spacing_to_t(s_edges, config)
    mids = 0.5 * (t_edges[:, 1:] + t_edges[:, :-1])
    viewdirs_enc = viewdir_inputs(rays.viewdirs, config) if config.use_viewdirs else None
    points = networks.point_inputs(_points(rays, mids), config)
    raw_rgb, raw_density = make_mlp(config).apply({"params": params["field"]}, points, viewdirs_enc)
    weights = interval_weights(jax.nn.relu(raw_density), t_edges, rays)
    result = volume_rendering.composite(
        weights, jax.nn.sigmoid(raw_rgb), mids, config.white_background,
        (t_edges[:, 0], t_edges[:, -1]),
    )  # fmt: skip
    final = {"s_edges": s_edges, "weights": weights, "rgb": result.rgb, "acc": result.acc,
             "depth": result.depth, "disparity": result.disparity}  # fmt: skip
    return proposals, final


class ProposalRayDraws(NamedTuple):
    """A batch's draws per ray: _uniforms' draws of the samples and, with
    --random_background, a background colour [batch, 3] (else None)."""

    uniforms: Any
    background: jnp.ndarray | None


class ProposalSampler(Sampler):
    kind = proposal_options.KIND
    sums = ("loss", "squared_error", "interlevel", "distortion", "acc_sum", "acc_min",
            "acc_max")  # fmt: skip
    # mip-NeRF 360's losses, as they enter the loss (before their weights).
    statistics = (Statistic("interlevel_loss", "interlevel {:.2e}"),
                  Statistic("distortion_loss", "distortion {:.2e}"))  # fmt: skip
    # Render groups of 8 times the training groups' samples (2048 rays of unbounded_cpu's
    # 44 samples): its hash fields' small layers keep a group in cache either way, and
    # fewer groups spend less on the per-group work (the resampling, the loop) and use
    # both cores better: unbounded_cpu's test views render in 0.87 to 0.92 of the
    # time (docs/unbounded.md, "Render time"), the pixels the same up to rounding.
    cpu_render_samples_per_group = 8 * grouping.CPU_SAMPLES_PER_GROUP

    def network_names(self, config: Config) -> tuple[str, ...]:
        return ("field", *(f"proposal_{level}" for level in range(config.proposal_levels)))

    def init_params(self, key: jax.Array, config: Config) -> Params:
        config = config.for_rendering()
        field_key, *proposal_keys = jax.random.split(key, 1 + config.proposal_levels)
        params = networks.init_networks(field_key, config, ("field",))
        for level, level_key in enumerate(proposal_keys):
            mlp = _proposal_mlp(level, config)
            shapes = jax.eval_shape(mlp.init, level_key, jnp.zeros((1, 1, 3)))["params"]
            params[f"proposal_{level}"] = networks.network_params(level_key, shapes)
        return params

    def sizing_samples_per_ray(self, config: Config) -> int:
        return config.proposal_levels * config.proposal_samples + config.final_samples

    def draws(
        self, key: jax.Array, batch: int, num_groups: int, config: Config, step: jax.Array
    ) -> Draws:
        """Per ray: ProposalRayDraws (the background from its own key, so the samples'
        draws are those of a run without); per group, with --proposal_anneal_steps, the
        step's annealing exponent."""
        background = None
        if config.random_background:
            background = jax.random.uniform(jax.random.fold_in(key, 1), (batch, 3))
        anneal = None
        if config.proposal_anneal_steps > 0:
            anneal = jnp.full((num_groups,), anneal_exponent(step, config))
        return Draws(ProposalRayDraws(_uniforms(key, batch, config), background), anneal)

    def group_loss(
        self, params: Params, state: Any, group: Group, config: Config, batch: int
    ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
        """The group's share of the batch loss: its squared error over 3 batch, plus
        the interlevel loss (and the distortion loss) over the batch's rays.

        With --random_background both the pixels and the render are composited on each
        ray's random colour, so that a ray of an opaque pixel must end opaque (a
        background left part transparent would show the colour), whatever
        --white_background says.
        """
        pixels = group.pixels
        draws, background = group.per_ray
        proposals, final = forward(params, group.rays, config, draws, group.per_group)
        rgb = final["rgb"]
        if background is not None:
            if config.white_background:  # forward put white behind; take it away.
                rgb = rgb - (1.0 - final["acc"][:, None])
            rgb = rgb + (1.0 - final["acc"][:, None]) * background
            pixels = on_background(pixels, background)
        squared_error = jnp.sum((rgb - pixels[:, :3]) ** 2)
        interlevel = sum(
            jnp.sum(interlevel_loss(final["s_edges"], final["weights"], edges, weights))
            for edges, weights in proposals
        )
        distortion = jnp.zeros(())
        if config.distortion_loss_weight > 0:
            distortion = jnp.sum(distortion_loss(final["s_edges"], final["weights"]))
        loss = (
            squared_error / 3.0
            + config.interlevel_loss_weight * interlevel
            + config.distortion_loss_weight * distortion
        ) / batch
        return loss, {
            "loss": loss, "squared_error": squared_error, "interlevel": interlevel,
            "distortion": distortion, **opacity_sums(final["acc"]),
        }  # fmt: skip

    def finish(self, sums: dict, grads: Params, batch: int) -> tuple:
        mse = sums["squared_error"] / (3 * batch)
        stats = {
            "mse_coarse": mse, "mse": mse, **opacity_statistics(sums, batch),
            "interlevel_loss": sums["interlevel"] / batch,
            "distortion_loss": sums["distortion"] / batch,
        }  # fmt: skip
        return sums["loss"], stats, grads

    def render_chunk(
        self, params: Params, state: Any, rays: Rays, config: Config, mesh: Mesh | None
    ) -> dict[str, jnp.ndarray]:
        def render_group(group_rays: Rays) -> dict[str, jnp.ndarray]:
            _, final = forward(params, group_rays, config)
            return {name: final[name] for name in ("rgb", "depth", "disparity", "acc")}

        return render_in_groups(self, render_group, rays, config, mesh)

    def step_evaluations_per_ray(self, stats: dict, config: Config) -> float:
        return float(self.sizing_samples_per_ray(config))


PROPOSAL = ProposalSampler()
