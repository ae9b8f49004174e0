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
from jaxnerf.nerf import grouping, model
from jaxnerf.nerf import rays as rays_lib
from jaxnerf.nerf.samplers.base import Group, combine_sums, group_size, zero_sums
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.training import ray_store


@flax.struct.dataclass
class TrainState:
    """Everything a checkpoint holds: the step, the parameters, Adam's moments, and
    the sampler's state (the occupancy sampler's grid, occupancy_grid.OccupancyGrid;
    None with the hierarchical one)."""

    step: jnp.ndarray
    params: Any
    opt_state: Any
    sampler_state: Any = None

    @property
    def model(self) -> model.TrainedModel:
        """What rendering needs of the state: the parameters and the sampler's state."""
        return model.TrainedModel(self.params, self.sampler_state)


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
    sampler = sampler_for(config)
    params = sampler.init_params(init_key, config)
    opt_state = make_optimizer(config).init(params)
    return TrainState(
        step=jnp.asarray(0, jnp.int32), params=params, opt_state=opt_state,
        sampler_state=sampler.init_state(config),
    )  # fmt: skip


def step_key(config: Config, step: jnp.ndarray) -> jax.Array:
    """The key of training step k depends only on (seed, k): resumed runs repeat."""
    _, train_key = jax.random.split(jax.random.key(config.seed))
    return jax.random.fold_in(train_key, step)


def loss_and_grads(
    params: Any,
    sampler_state: Any,
    key: jax.Array,
    rays: rays_lib.Rays,
    pixels: jnp.ndarray,
    config: Config,
    mesh: Any = None,
    step: jax.Array | int = 0,
) -> tuple[jnp.ndarray, dict[str, jnp.ndarray], Any]:
    """The sampler's loss against pixels [batch, C], its statistics and its gradient,
    computed group by group (samplers.base.group_size).

    The draws of the whole batch are made first (Sampler.draws), so that the
    hierarchical sampler's result is the same, up to the order of float sums, whatever
    the grouping (the occupancy sampler's groups each have their share of the budget,
    so there the grouping decides which rays fit). Only one group's activations are
    alive at a time: memory is bounded by the group, not the batch.
    mesh: the mesh the rays are split over (every group is split over it), or None.
    step: the train step's number (Sampler.draws).
    Returns: loss, the sampler's statistics (Sampler.finish), gradients.
    """
    sampler = sampler_for(config)
    batch = pixels.shape[0]
    num_groups = batch // group_size(sampler, batch, config, 1 if mesh is None else mesh.size)
    draws = sampler.draws(key, batch, num_groups, config, jnp.asarray(step))
    grad_fn = jax.value_and_grad(sampler.group_loss, has_aux=True)
    if num_groups == 1:
        first = jax.tree.map(lambda x: x[0], draws.per_group)
        group = Group(rays, pixels, draws.per_ray, first)
        (_, sums), grads = grad_fn(params, sampler_state, group, config, batch)
    else:

        def add_group(carry, group: Group):
            (_, sums), grads = grad_fn(params, sampler_state, group, config, batch)
            total_sums, total_grads = carry
            return (combine_sums(total_sums, sums), jax.tree.map(jnp.add, total_grads, grads)), None

        start = (zero_sums(sampler.sums), jax.tree.map(jnp.zeros_like, params))
        split = grouping.to_groups((rays, pixels, draws.per_ray), num_groups, mesh)
        groups = Group(*split, draws.per_group)
        (sums, grads), _ = jax.lax.scan(add_group, start, groups)
    return sampler.finish(sums, grads, batch)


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
    sampler = sampler_for(config)
    state_key = jax.random.fold_in(step_key(config, state.step), 1)
    sampler_state = sampler.updated_state(
        state.sampler_state, state.params, state.step, state_key, config
    )
    loss, stats, grads = loss_and_grads(
        state.params, sampler_state, render_key, rays, pixels, config, mesh, state.step
    )
    stats.update(sampler.state_stats(sampler_state))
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
    new_state = TrainState(
        step=state.step + 1, params=params, opt_state=opt_state, sampler_state=sampler_state
    )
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
