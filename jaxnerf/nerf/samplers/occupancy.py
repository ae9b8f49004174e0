"""The occupancy sampler: one network, rays marched through an occupancy grid of the
scene's box that skips empty space (Instant-NGP's, nerfacc's), its samples packed into
a fixed budget (ray_marching.py). Its state is the grid (occupancy_grid.OccupancyGrid),
updated from the network's density on a schedule."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from jaxnerf.config import Config
from jaxnerf.nerf import contraction, field_queries, ray_marching
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf.networks import Params, make_mlp, point_inputs, viewdir_inputs
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers import occupancy_options
from jaxnerf.nerf.samplers.base import (
    RAY_IO_BYTES,
    Draws,
    Group,
    Sampler,
    Statistic,
    on_background,
    opacity_statistics,
    opacity_sums,
    render_sample_bytes,
)


def _packed_points(
    rays: Rays, ray_index: jnp.ndarray, t: jnp.ndarray, config: Config
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Rows [S] of packed samples (unused slots clipped) and their points as the network
    takes them (point_inputs): [S, dx]."""
    rows = jnp.minimum(ray_index, rays.origins.shape[0] - 1)
    points = rays.origins[rows] + t[:, None] * rays.directions[rows]
    return rows, point_inputs(points, config)


def packed_field(params: Params, rays: Rays, config: Config) -> ray_marching.Field:
    """The network as a function of packed samples of `rays`.

    params: the network's parameters (init_params(...)["field"]).
    rays: Rays [batch]; the field maps (ray_index [S], t [S]) to (rgb [S, 3] after the
      sigmoid, raw density [S]); ray indices past the batch (unused slots) are clipped.
    """
    mlp = make_mlp(config)
    viewdirs_enc = None
    if config.use_viewdirs:  # Encoded once per ray, gathered per sample.
        viewdirs_enc = viewdir_inputs(rays.viewdirs, config)

    def field(ray_index: jnp.ndarray, t: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        rows, points_enc = _packed_points(rays, ray_index, t, config)
        dirs = None if viewdirs_enc is None else viewdirs_enc[rows]
        raw_rgb, raw_density = mlp.apply({"params": params}, points_enc[:, None, :], dirs)
        return jax.nn.sigmoid(raw_rgb[:, 0]), raw_density[:, 0]

    return field


def packed_density(params: Params, rays: Rays, config: Config) -> ray_marching.DensityField:
    """packed_field's raw density alone (the trunk of the network, no colour branch)."""
    mlp = make_mlp(config)

    def density(ray_index: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
        _, points_enc = _packed_points(rays, ray_index, t, config)
        raw = mlp.apply({"params": params}, points_enc[:, None, :], None, density_only=True)
        return raw[:, 0]

    return density


def grid_cells_per_update(config: Config) -> int:
    """Cells visited per grid update: --grid_update_cells, or an eighth of the grid."""
    cells = config.grid_resolution**3
    return min(cells, config.grid_update_cells or max(1, cells // 8))


def first_grid_update(config: Config) -> int:
    """The step of the first grid update: the first multiple of grid_update_every at
    or after grid_warmup_steps (updates inside the warm-up would change nothing)."""
    every = config.grid_update_every
    return -(-config.grid_warmup_steps // every) * every


def grid_point_density(params: Params, points: jnp.ndarray, config: Config) -> jnp.ndarray:
    """The field's density at points [M, 3] of the grid's box: world points, or with
    scene contraction contracted ones (mapped back to the world, where the field
    contracts them again; the corners of [-2, 2]^3 beyond the ball of radius 2, which
    no world point reaches, are empty)."""
    if not config.scene_contraction:
        return field_queries.density_at(params, points, config)
    world = contraction.uncontract(points, config.contraction_radius)
    reached = jnp.sum(points * points, axis=-1) < contraction.CONTRACTED_RADIUS**2
    return jnp.where(reached, field_queries.density_at(params, world, config), 0.0)


def updated_grid(
    grid: grid_lib.OccupancyGrid, params: Params, step: jnp.ndarray, key: jax.Array,
    config: Config,
) -> grid_lib.OccupancyGrid:  # fmt: skip
    """The grid as step `step` sees it, then thresholded into occupancy.

    Every cell counts as occupied until the first update (first_grid_update), at the
    end of the warm-up, which visits every cell, so thresholding starts from a grid of
    the whole box. Later updates, on the multiples of grid_update_every, visit
    grid_cells_per_update cells of the sweep and grid_update_occupied_cells occupied
    ones. Other steps leave the grid unchanged. Traced; the updates run only on
    their steps (lax.switch).
    """
    box = config.grid_bounds
    step_length = grid_lib.march_step(box, config.march_steps)

    def visit(grid: grid_lib.OccupancyGrid, cells: int, occupied_cells: int):
        density = grid_lib.update_grid(
            grid.density,
            lambda points: grid_point_density(params["field"], points, config),
            key,
            step // config.grid_update_every,
            grid_lib.GridUpdate(box, config.grid_decay, cells, occupied_cells),
            grid.occupied,
        )
        occupied = grid_lib.occupied_cells(density, step_length, config.grid_threshold)
        return grid_lib.OccupancyGrid(density, occupied.reshape(density.shape))

    def whole(grid: grid_lib.OccupancyGrid) -> grid_lib.OccupancyGrid:
        return visit(grid, config.grid_resolution**3, 0)

    def sweep(grid: grid_lib.OccupancyGrid) -> grid_lib.OccupancyGrid:
        return visit(grid, grid_cells_per_update(config), config.grid_update_occupied_cells)

    first = first_grid_update(config)
    on_update = (step % config.grid_update_every == 0) & (step >= first)
    branch = jnp.where(on_update, jnp.where(step == first, 1, 2), 0)
    return jax.lax.switch(branch, [lambda g: g, whole, sweep], grid)


class MarchRayDraws(NamedTuple):
    """A batch's draws per ray: the march's jitter [batch] and, with
    --random_background, a background colour [batch, 3] (else None)."""

    jitter: jnp.ndarray
    background: jnp.ndarray | None


class Occupancy(Sampler):
    kind = occupancy_options.KIND
    sums = ("squared_error", "num_fit", "acc_sum", "acc_min", "acc_max", "num_samples",
            "num_empty")  # fmt: skip
    # Network evaluations per ray of the batch; the fractions of the batch that fit the
    # budget and whose march kept no step; the grid's occupied fraction.
    statistics = (
        Statistic("samples_per_ray", "{:.1f} samples/ray"), Statistic("rays_fit", "{:.0%} fit"),
        Statistic("rays_empty", "{:.0%} empty"), Statistic("grid_occupied", "grid {:.1%}"),
    )  # fmt: skip

    def network_names(self, config: Config) -> tuple[str, ...]:
        return ("field",)

    def init_state(self, config: Config) -> grid_lib.OccupancyGrid:
        return grid_lib.init_grid(config.grid_resolution)

    def updated_state(self, state, params, step, key, config) -> grid_lib.OccupancyGrid:
        return updated_grid(state, params, step, key, config)

    def state_stats(self, state: grid_lib.OccupancyGrid) -> dict[str, jnp.ndarray]:
        return {"grid_occupied": jnp.mean(state.occupied.astype(jnp.float32))}

    def sizing_samples_per_ray(self, config: Config) -> int:
        return config.samples_per_ray

    def draws(
        self, key: jax.Array, batch: int, num_groups: int, config: Config, step: jax.Array
    ) -> Draws:
        """Per ray: MarchRayDraws; per group: the key of its density noise."""
        jitter_key, noise_key, background_key = jax.random.split(key, 3)
        jitter = jax.random.uniform(jitter_key, (batch,))
        background = None
        if config.random_background:
            background = jax.random.uniform(background_key, (batch, 3))
        return Draws(MarchRayDraws(jitter, background), jax.random.split(noise_key, num_groups))

    def group_loss(
        self, params: Params, state: grid_lib.OccupancyGrid, group: Group, config: Config,
        batch: int,
    ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:  # fmt: skip
        """The group's summed squared error over its rays whose samples fit the budget
        (ray_marching.train_pass), and its statistics; pixels with a background are
        composited here on it."""
        rays, pixels = group.rays, group.pixels
        jitter, background = group.per_ray
        key = group.per_group
        if background is not None:
            pixels = on_background(pixels, background)
        noise = None
        if config.density_noise > 0:
            slots = rays.origins.shape[0] * config.samples_per_ray
            noise = config.density_noise * jax.random.normal(key, (slots,))
        phase = None
        if config.max_samples_per_ray > 0:
            phase = jax.random.uniform(jax.random.fold_in(key, 1), (rays.origins.shape[0],))
        field = packed_field(params["field"], rays, config)
        density = packed_density(params["field"], rays, config)
        draws = ray_marching.MarchDraws(jitter, noise, background, phase)
        result = ray_marching.train_pass(field, rays, state.occupied, config, draws, density)
        fits = result.fits
        squared_error = jnp.sum(jnp.where(fits[:, None], (result.rgb - pixels) ** 2, 0.0))
        return squared_error, {
            "squared_error": squared_error,
            "num_fit": jnp.sum(fits, dtype=jnp.float32),
            **opacity_sums(result.acc, fits),
            "num_samples": jnp.sum(result.num_samples, dtype=jnp.float32),
            "num_empty": jnp.sum(result.num_kept == 0, dtype=jnp.float32),
        }

    def finish(self, sums: dict, grads: Params, batch: int) -> tuple:
        """The MSE over the rays that fit, and the statistics (but the grid's)."""
        num_fit = sums["num_fit"]
        scale = 1.0 / (3.0 * jnp.maximum(num_fit, 1.0))
        grads = jax.tree.map(lambda g: g * scale, grads)
        mse = sums["squared_error"] * scale
        stats = {
            "mse_coarse": mse,
            "mse": mse,
            **opacity_statistics(sums, jnp.maximum(num_fit, 1.0)),
            "samples_per_ray": sums["num_samples"] / batch,
            "rays_fit": num_fit / batch,
            "rays_empty": sums["num_empty"] / batch,
        }
        return mse, stats, grads

    def render_chunk(
        self, params: Params, state: grid_lib.OccupancyGrid, rays: Rays, config: Config,
        mesh: Mesh | None,
    ) -> dict[str, jnp.ndarray]:  # fmt: skip
        if state is None:
            raise ValueError("The occupancy sampler renders with the run's grid: pass it.")
        field = packed_field(params["field"], rays, config)
        result = ray_marching.render_rounds(field, rays, state.occupied, config)
        return {"rgb": result.rgb, "depth": result.depth, "disparity": result.disparity,
                "acc": result.acc, "samples": result.num_samples}  # fmt: skip

    def chunk_limits(self, budget: int, config: Config, num_devices: int) -> tuple[int, int]:
        # The march of every ray is held at once (distances, masks, its step table);
        # a round's samples are bounded by ray_marching.RENDER_ROUND_SAMPLES.
        rounds = ray_marching.RENDER_ROUND_SAMPLES * render_sample_bytes(config)
        per_ray = 24 * ray_marching.num_march_steps(config) + RAY_IO_BYTES
        return num_devices, (budget - rounds) // per_ray


OCCUPANCY = Occupancy()
