"""The train state, the learning-rate schedule, the loss and the jitted train step."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.metrics.image_quality import mse_to_psnr
from jaxnerf.nerf import model, networks, ray_marching
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf import rays as rays_lib
from jaxnerf.training import ray_store


@flax.struct.dataclass
class TrainState:
    """Everything a checkpoint holds: the step, the parameters, Adam's moments, and
    the occupancy sampler's grid (grid.OccupancyGrid; None with the hierarchical one)."""

    step: jnp.ndarray
    params: Any
    opt_state: Any
    grid: Any = None


def learning_rate(step: jnp.ndarray | int, config: Config) -> jnp.ndarray:
    """The learning rate of step `step`, by --lr_schedule, with optional warm-up.

    log_linear (JaxNeRF's): lr_init * (lr_final / lr_init)^(step / max_steps), held at
    lr_final past max_steps. exponential_original (the original NeRF code's Keras
    ExponentialDecay, not staircased): lr_init * 0.1^(step / lr_decay_steps), which
    keeps falling past lr_decay_steps.
    The warm-up (as in JaxNeRF) scales either by a factor rising from lr_warmup_mult
    to 1 along a half cosine over lr_warmup_steps.
    """
    if config.lr_schedule == "exponential_original":
        rate = config.lr_init * jnp.power(0.1, step / config.lr_decay_steps)
    else:
        progress = jnp.clip(step / config.max_steps, 0.0, 1.0)
        log_rate = jnp.log(config.lr_init) * (1 - progress) + jnp.log(config.lr_final) * progress
        rate = jnp.exp(log_rate)
    if config.lr_warmup_steps > 0:
        warm = jnp.clip(step / config.lr_warmup_steps, 0.0, 1.0)
        mult = config.lr_warmup_mult + (1 - config.lr_warmup_mult) * jnp.sin(0.5 * jnp.pi * warm)
        rate = rate * mult
    return rate


def make_optimizer(config: Config) -> optax.GradientTransformation:
    """Adam (beta1 0.9, beta2 0.999, eps --adam_eps) on the schedule of learning_rate.

    optax adds eps to sqrt(v_hat) (Adam's Algorithm 1); Keras, which the original code
    uses, adds it to sqrt(v) ("epsilon hat"), the same as optax with eps / sqrt(1 -
    0.999^t): the two differ only in Adam's first few thousand steps, and only where
    gradients are as small as eps.

    With --encoding=hash the hash tables have their own Adam (optax.multi_transform):
    Instant-NGP's beta1, beta2 and eps (the hash_adam_* flags) on the schedule times
    --hash_lr_mult; the MLPs keep the Adam above, after --hash_mlp_l2 times their
    kernels is added to the kernels' gradient where it is above 0 (only then is it in
    the chain, so that the state of runs without it stays as it was). Without
    --encoding=hash the optimizer, and so its state, is the plain Adam.
    """
    adam = optax.adam(functools.partial(learning_rate, config=config), eps=config.adam_eps)
    if config.encoding != "hash":
        return adam
    mlp_adam = adam
    if config.hash_mlp_l2 > 0:
        mlp_adam = optax.chain(optax.add_decayed_weights(config.hash_mlp_l2, _kernels), adam)
    table_adam = optax.adam(
        functools.partial(_table_learning_rate, config=config),
        b1=config.hash_adam_beta1,
        b2=config.hash_adam_beta2,
        eps=config.hash_adam_eps,
    )
    return optax.multi_transform({"mlp": mlp_adam, "hash_table": table_adam}, _parameter_groups)


def _kernels(params: Any) -> Any:
    """True at the MLP kernels (the leaves named "kernel"), False elsewhere."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params
    )


def _table_learning_rate(step: jnp.ndarray | int, config: Config) -> jnp.ndarray:
    return config.hash_lr_mult * learning_rate(step, config)


def _parameter_groups(params: Any) -> Any:
    """The optimizer group of every parameter: "hash_table" for the hash tables (the
    leaves of that name), "mlp" for the rest."""

    def group(path: tuple, _: Any) -> str:
        last = path[-1]
        return "hash_table" if getattr(last, "key", None) == "hash_table" else "mlp"

    return jax.tree_util.tree_map_with_path(group, params)


def init_state(config: Config) -> TrainState:
    """The state at step 0: parameters drawn from the seed, fresh Adam moments."""
    # The optimizer's initial state does not depend on its schedule or step size.
    return _init_state(dataclasses.replace(config.for_rendering(), seed=config.seed))


def state_shapes(config: Config) -> TrainState:
    """init_state(config) as jax.ShapeDtypeStructs on the default device, computed by
    tracing alone: the template a restore needs, without compiling the init program
    (a compile that would otherwise start every evaluation, render and export)."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shapes = jax.eval_shape(lambda: init_state(config))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), shapes)


# One program, rather than the dozens of one-operation programs that running Flax's
# init op by op compiles, each of them apart, at the start of every run.
@functools.partial(jax.jit, static_argnames="config")
def _init_state(config: Config) -> TrainState:
    init_key, _ = jax.random.split(jax.random.key(config.seed))
    params = networks.init_params(init_key, config)
    opt_state = make_optimizer(config).init(params)
    grid = grid_lib.init_grid(config.grid_resolution) if config.sampler == "occupancy" else None
    return TrainState(
        step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_state, grid=grid
    )


def grid_cells_per_update(config: Config) -> int:
    """Cells visited per grid update: --grid_update_cells, or an eighth of the grid."""
    cells = config.grid_resolution**3
    return min(cells, config.grid_update_cells or max(1, cells // 8))


def first_grid_update(config: Config) -> int:
    """The step of the first grid update: the first multiple of grid_update_every at
    or after grid_warmup_steps (updates inside the warm-up would change nothing)."""
    every = config.grid_update_every
    return -(-config.grid_warmup_steps // every) * every


def updated_grid(
    grid: grid_lib.OccupancyGrid, params: Any, step: jnp.ndarray, key: jax.Array, config: Config
) -> grid_lib.OccupancyGrid:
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
            lambda points: model.density_at(params["field"], points, config),
            key,
            step // config.grid_update_every,
            cells,
            box,
            config.grid_decay,
            grid.occupied,
            occupied_cells,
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


def step_key(config: Config, step: jnp.ndarray) -> jax.Array:
    """The key of training step k depends only on (seed, k): resumed runs repeat."""
    _, train_key = jax.random.split(jax.random.key(config.seed))
    return jax.random.fold_in(train_key, step)


def _group_loss(
    params: Any,
    rays: rays_lib.Rays,
    pixels: jnp.ndarray,
    noise: model.RayNoise,
    config: Config,
    batch_size: int,
) -> tuple[jnp.ndarray, tuple[jnp.ndarray, ...]]:
    """A group's share of the batch loss, and its sums for the batch statistics."""
    results = model.render_rays(params, rays, config, noise)
    squared_errors = [jnp.sum((result.rgb - pixels) ** 2) for result in results]
    acc = results[-1].acc
    sums = (squared_errors[0], squared_errors[-1], jnp.sum(acc), jnp.min(acc), jnp.max(acc))
    return sum(squared_errors) / (3 * batch_size), sums


def loss_and_grads(
    params: Any,
    key: jax.Array,
    rays: rays_lib.Rays,
    pixels: jnp.ndarray,
    config: Config,
    mesh: Any = None,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray], Any]:
    """The loss (sum of the coarse and fine MSE against pixels [batch, 3]), its
    statistics and its gradient, computed group by group (model.group_size).

    The draws of the whole batch are made first (model.draw_noise), so the result is
    the same, up to the order of float sums, whatever the grouping. Only one group's
    activations are alive at a time: memory is bounded by the group, not the batch.
    mesh: the mesh the rays are split over (every group is split over it), or None.
    Returns: loss, {"mse_coarse", "mse", "acc", "acc_min", "acc_max"}, gradients.
    """
    batch = pixels.shape[0]
    noise = model.draw_noise(key, batch, config)
    num_groups = batch // model.group_size(batch, config, 1 if mesh is None else mesh.size)
    grad_fn = jax.value_and_grad(_group_loss, has_aux=True)
    if num_groups == 1:
        (loss, sums), grads = grad_fn(params, rays, pixels, noise, config, batch)
    else:

        def add_group(carry, group):
            (loss, sums), grads = grad_fn(params, *group, config, batch)
            total_loss, total_sums, total_grads = carry
            summed = tuple(a + b for a, b in zip(total_sums[:3], sums[:3], strict=True))
            extremes = (jnp.minimum(total_sums[3], sums[3]), jnp.maximum(total_sums[4], sums[4]))
            combined = summed + extremes
            return (total_loss + loss, combined, jax.tree.map(jnp.add, total_grads, grads)), None

        zero = jnp.zeros((), jnp.float32)
        start = (zero, (zero, zero, zero, jnp.inf, -jnp.inf), jax.tree.map(jnp.zeros_like, params))
        groups = model.to_groups((rays, pixels, noise), num_groups, mesh)
        (loss, sums, grads), _ = jax.lax.scan(add_group, start, groups)
    sq_coarse, sq_fine, acc_sum, acc_min, acc_max = sums
    stats = {
        "mse_coarse": sq_coarse / (3 * batch),
        "mse": sq_fine / (3 * batch),
        "acc": acc_sum / batch,
        "acc_min": acc_min,
        "acc_max": acc_max,
    }
    return loss, stats, grads


def _occupancy_group_loss(
    params: Any,
    rays: rays_lib.Rays,
    pixels: jnp.ndarray,
    jitter: jnp.ndarray,
    background: jnp.ndarray | None,
    key: jax.Array,
    occupied: jnp.ndarray,
    config: Config,
) -> tuple[jnp.ndarray, tuple[jnp.ndarray, ...]]:
    """A group's summed squared error over the rays that fit, and its statistics' sums.

    pixels: [group, 3] colours, or with a background [group, 3] colours, [group, 4]
      premultiplied colours and alpha, composited here on it.
    """
    if background is not None:
        pixels = pixels[:, :3] + (1.0 - pixels[:, 3:]) * background
    noise = None
    if config.density_noise > 0:
        slots = rays.origins.shape[0] * config.samples_per_ray
        noise = config.density_noise * jax.random.normal(key, (slots,))
    phase = None
    if config.max_samples_per_ray > 0:
        phase = jax.random.uniform(jax.random.fold_in(key, 1), (rays.origins.shape[0],))
    field = model.packed_field(params["field"], rays, config)
    density = model.packed_density(params["field"], rays, config)
    result = ray_marching.train_pass(
        field, rays, occupied, config, jitter, noise, background, density, phase
    )
    fits = result.fits
    squared_error = jnp.sum(jnp.where(fits[:, None], (result.rgb - pixels) ** 2, 0.0))
    sums = (
        squared_error,
        jnp.sum(fits, dtype=jnp.float32),
        jnp.sum(jnp.where(fits, result.acc, 0.0)),
        jnp.min(jnp.where(fits, result.acc, jnp.inf)),
        jnp.max(jnp.where(fits, result.acc, -jnp.inf)),
        jnp.sum(result.num_samples, dtype=jnp.float32),
        jnp.sum(result.num_kept == 0, dtype=jnp.float32),
    )
    return squared_error, sums


def occupancy_loss_and_grads(
    params: Any,
    occupied: jnp.ndarray,
    key: jax.Array,
    rays: rays_lib.Rays,
    pixels: jnp.ndarray,
    config: Config,
    mesh: Any = None,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray], Any]:
    """loss_and_grads for the occupancy sampler: the MSE over the rays of the batch
    whose samples fit the step's budget (marching.train_pass), group by group.

    Each group of rays (model.group_size) has its share of the budget, so unlike the
    hierarchical sampler the grouping decides which rays fit.
    Returns: loss, {"mse_coarse" (= "mse"), "mse", "acc", "acc_min", "acc_max",
      "samples_per_ray" (network evaluations per ray of the batch), "rays_fit" and
      "rays_empty" (fractions of the batch that fit, and whose march kept no step)},
      gradients.
    """
    batch = pixels.shape[0]
    jitter_key, noise_key, background_key = jax.random.split(key, 3)
    jitter = jax.random.uniform(jitter_key, (batch,))
    background = None
    if config.random_background:
        background = jax.random.uniform(background_key, (batch, 3))
    num_groups = batch // model.group_size(batch, config, 1 if mesh is None else mesh.size)
    keys = jax.random.split(noise_key, num_groups)
    grad_fn = jax.value_and_grad(_occupancy_group_loss, has_aux=True)
    if num_groups == 1:
        (_, sums), grads = grad_fn(
            params, rays, pixels, jitter, background, keys[0], occupied, config
        )
    else:

        def add_group(carry, group):
            group_rays, group_pixels, group_jitter, group_background, group_key = group
            (_, sums), grads = grad_fn(
                params, group_rays, group_pixels, group_jitter, group_background, group_key,
                occupied, config,
            )  # fmt: skip
            total_sums, total_grads = carry
            combined = (
                *(a + b for a, b in zip(total_sums[:3], sums[:3], strict=True)),
                jnp.minimum(total_sums[3], sums[3]),
                jnp.maximum(total_sums[4], sums[4]),
                *(a + b for a, b in zip(total_sums[5:], sums[5:], strict=True)),
            )
            return (combined, jax.tree.map(jnp.add, total_grads, grads)), None

        zero = jnp.zeros((), jnp.float32)
        start_sums = (zero, zero, zero, jnp.asarray(jnp.inf), jnp.asarray(-jnp.inf), zero, zero)
        groups = model.to_groups((rays, pixels, jitter, background), num_groups, mesh) + (keys,)
        (sums, grads), _ = jax.lax.scan(
            add_group, (start_sums, jax.tree.map(jnp.zeros_like, params)), groups
        )
    squared_error, num_fit, acc_sum, acc_min, acc_max, num_samples, num_empty = sums
    scale = 1.0 / (3.0 * jnp.maximum(num_fit, 1.0))
    grads = jax.tree.map(lambda g: g * scale, grads)
    mse = squared_error * scale
    stats = {
        "mse_coarse": mse,
        "mse": mse,
        "acc": acc_sum / jnp.maximum(num_fit, 1.0),
        "acc_min": acc_min,
        "acc_max": acc_max,
        "samples_per_ray": num_samples / batch,
        "rays_fit": num_fit / batch,
        "rays_empty": num_empty / batch,
    }
    return mse, stats, grads


@functools.partial(
    jax.jit, static_argnames=("config", "layout"), donate_argnames=("state",)
)  # fmt: skip
def train_step(
    state: TrainState,
    all_rays: rays_lib.Rays,
    all_pixels: jnp.ndarray,
    config: Config,
    layout: ray_store.RayLayout | None = None,
    ray_subset: jnp.ndarray | None = None,
) -> tuple[TrainState, dict[str, jnp.ndarray]]:
    """One Adam step on batch_size rays drawn at random from all training rays.

    all_rays: Rays with leading shape [num_rays], every training ray (or, with a
      layout, the ray store [slots] split over the layout's devices).
    all_pixels: [num_rays, 3] (or [slots, 3]) float32, their colours.
    layout: None: one device, everything on it. Else the store's layout
      (ray_store.load_train_rays): the batch is split along rays over the mesh, the
      state is replicated; the batch drawn is the same whatever the device count.
    ray_subset: optional [num_subset] int32 global ray indices (e.g. the central rays
      of central_ray_indices); the batch is then drawn from these only.
    Returns: the next state and {"loss", "psnr", "mse", "mse_coarse", "acc",
      "acc_min", "acc_max", "lr", "finite"} (acc*: opacity of the fine render over the
      batch); a step whose loss or gradients are not finite changes no parameter.
    """
    batch_key, render_key = jax.random.split(step_key(config, state.step))
    if ray_subset is None:
        num_rays = all_pixels.shape[0] if layout is None else layout.num_rays
        index = jax.random.randint(batch_key, (config.batch_size,), 0, num_rays)
    else:
        pick = jax.random.randint(batch_key, (config.batch_size,), 0, ray_subset.shape[0])
        index = ray_subset[pick]
    if layout is None:
        rays, pixels = jax.tree.map(lambda x: x[index], all_rays), all_pixels[index]
    else:
        rays, pixels = ray_store.gather_batch(all_rays, all_pixels, index, layout)
    mesh = None if layout is None else layout.mesh
    grid = state.grid
    if config.sampler == "occupancy":
        grid_key = jax.random.fold_in(step_key(config, state.step), 1)
        grid = updated_grid(grid, state.params, state.step, grid_key, config)
        loss, stats, grads = occupancy_loss_and_grads(
            state.params, grid.occupied, render_key, rays, pixels, config, mesh
        )
        stats["grid_occupied"] = jnp.mean(grid.occupied.astype(jnp.float32))
    else:
        loss, stats, grads = loss_and_grads(state.params, render_key, rays, pixels, config, mesh)
    updates, opt_state = make_optimizer(config).update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    # A non-finite loss or gradient must not reach the parameters or Adam's moments:
    # such a step is skipped (the step counter still advances, keeping keys aligned).
    finite = jnp.isfinite(loss) & jnp.all(
        jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
    )
    params, opt_state = jax.tree.map(
        lambda new, old: jnp.where(finite, new, old),
        (params, opt_state),
        (state.params, state.opt_state),
    )
    stats = dict(stats, loss=loss, psnr=mse_to_psnr(stats["mse"]), finite=finite)
    stats["lr"] = learning_rate(state.step, config)
    new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, grid=grid)
    if layout is not None:
        new_state, stats = devices.constrain_replicated((new_state, stats), layout.mesh)
    return new_state, stats


def central_ray_indices(num_images: int, height: int, width: int, fraction: float) -> np.ndarray:
    """Indices of the rays in the central crop of every image, as the paper's code crops.

    The rays are those of datasets.split_rays: image-major, then row, then column. The
    crop keeps rows [h/2 - dh, h/2 + dh) with dh = floor(floor(h/2) * fraction), and
    the same for columns. Returns [num_images * 2dh * 2dw] int32 (empty when dh or dw
    is 0).
    """
    half_h, half_w = int(height // 2 * fraction), int(width // 2 * fraction)
    rows = np.arange(height // 2 - half_h, height // 2 + half_h)
    cols = np.arange(width // 2 - half_w, width // 2 + half_w)
    images = np.arange(num_images)
    index = (images[:, None, None] * height + rows[None, :, None]) * width + cols[None, None, :]
    return index.reshape(-1).astype(np.int32)
