"""What every sampler provides: the one interface that training, rendering and the apps
see, whatever places a ray's samples.

A sampler is a stateless object; everything it keeps from step to step is its state
(None, or a pytree such as the occupancy grid), held in the train state and the
checkpoints beside the parameters. Training runs a batch group by group
(grouping.group_size): the sampler draws the batch's randomness, gives each group's
loss with its statistics as named sums, and turns the summed statistics into the
step's. Rendering takes one chunk of rays at a time.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxnerf.config import Config
from jaxnerf.nerf import encoding, grouping, networks
from jaxnerf.nerf.networks import Params
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind

# Bytes each ray of a render chunk holds whatever the grouping: its inputs, its outputs
# and their host copies.
RAY_IO_BYTES = 4 * 32


def render_sample_bytes(config: Config) -> int:
    """An upper estimate of the renderer's memory per sample (forward pass only): a
    few activations of the widest layer and the encoded input (with the hash encoding,
    the 8 corners' rows, weights and features of every level)."""
    encoded = encoding.encoded_size(3, config.num_freqs_xyz, config.include_input)
    if config.encoding == "hash":
        encoded = 8 * config.hash_levels * (2 + config.hash_features_per_level)
    return 4 * (4 * max(config.net_width, config.net_width_viewdirs) + 2 * encoded + 16)


# Statistics a group reports that combine over groups by their extreme, not their sum.
_EXTREMES = {"acc_min": (jnp.minimum, jnp.inf), "acc_max": (jnp.maximum, -jnp.inf)}


def combine_sums(total: dict[str, jnp.ndarray], group: dict[str, jnp.ndarray]) -> dict:
    """Two groups' statistics as one: sums added, extremes (acc_min, acc_max) kept."""
    return {name: _EXTREMES.get(name, (jnp.add,))[0](total[name], group[name]) for name in total}


def opacity_sums(acc: jnp.ndarray, counted: jnp.ndarray | None = None) -> dict:
    """A group's opacity statistics: "acc_sum", "acc_min", "acc_max" of acc [group]
    (over the rays where counted [group] holds, where given)."""
    if counted is None:
        return {"acc_sum": jnp.sum(acc), "acc_min": jnp.min(acc), "acc_max": jnp.max(acc)}
    return {
        "acc_sum": jnp.sum(jnp.where(counted, acc, 0.0)),
        "acc_min": jnp.min(jnp.where(counted, acc, jnp.inf)),
        "acc_max": jnp.max(jnp.where(counted, acc, -jnp.inf)),
    }


def opacity_statistics(sums: dict, count: jnp.ndarray | int) -> dict:
    """The step's "acc" (the mean over `count` rays), "acc_min" and "acc_max", from the
    groups' summed opacity_sums."""
    return {"acc": sums["acc_sum"] / count, "acc_min": sums["acc_min"], "acc_max": sums["acc_max"]}


def on_background(pixels: jnp.ndarray, background: jnp.ndarray) -> jnp.ndarray:
    """Training pixels [group, 4] (colour premultiplied by alpha, and alpha) composited
    on each ray's background colour [group, 3]: [group, 3]."""
    return pixels[:, :3] + (1.0 - pixels[:, 3:]) * background


def zero_sums(names: tuple[str, ...]) -> dict[str, jnp.ndarray]:
    """The statistics of no group: 0 for sums, +-inf for the extremes."""
    zero = jnp.zeros((), jnp.float32)
    return {name: jnp.asarray(_EXTREMES[name][1]) if name in _EXTREMES else zero for name in names}


class Draws(NamedTuple):
    """A train step's randomness, drawn for the whole batch up front (Sampler.draws).

    per_ray: a tree of [batch, ...] arrays (the sampler's own record), split into the
      groups with the rays; None where it draws nothing per ray.
    per_group: a tree of [num_groups, ...] arrays, one row per group; or None.
    """

    per_ray: Any
    per_group: Any


class Group(NamedTuple):
    """One group of a training batch, as group_loss sees it.

    rays: Rays [group]. pixels: [group, 3] colours, or with --random_background [group,
    4] premultiplied colours and alpha. per_ray, per_group: the group's rows of the
    batch's Draws.
    """

    rays: Rays
    pixels: jnp.ndarray
    per_ray: Any
    per_group: Any


# The statistics every sampler's finish gives (train_step adds "loss", "psnr", "lr"
# and "finite"): the MSE of the final and the first pass, the opacity's mean and range.
COMMON_STATISTICS = ("mse", "mse_coarse", "acc", "acc_min", "acc_max")


@dataclasses.dataclass(frozen=True)
class Statistic:
    """A statistic of a train step beyond COMMON_STATISTICS, from finish or state_stats:
    its name (in the step's statistics and metrics.jsonl) and how a progress line
    shows it, a format of its value ("{:.1f} samples/ray")."""

    name: str
    shown: str


class Sampler:
    """The base of the samplers (hierarchical.py, occupancy.py): defaults that the
    implementations override where they differ."""

    # Its name and what it can do, declared in its options module (*_options.py) for
    # the config's checks.
    kind: SamplerKind = SamplerKind("", composites_random_background=False,
                                    contracts_space=False)  # fmt: skip
    # The names of group_loss's statistics, in the order they accumulate.
    sums: tuple[str, ...] = ()
    # The step's statistics it gives beyond COMMON_STATISTICS (finish's, then
    # state_stats'), each shown on the progress line.
    statistics: tuple[Statistic, ...] = ()
    # Samples per render group on a CPU (when --group_rays is 0): the training groups'
    # by default.
    cpu_render_samples_per_group: int = grouping.CPU_SAMPLES_PER_GROUP

    # Parameters and state.

    def network_names(self, config: Config) -> tuple[str, ...]:
        """The networks of the parameter tree, in the order their keys are drawn."""
        raise NotImplementedError

    def scene_network(self, config: Config) -> str:
        """The network whose density is the scene's (the final pass's): what a mesh is
        cut from. The first of network_names by default."""
        return self.network_names(config)[0]

    def init_params(self, key: jax.Array, config: Config) -> Params:
        """The parameters at step 0: {name: one network's parameters}."""
        return networks.init_networks(key, config.for_rendering(), self.network_names(config))

    def init_state(self, config: Config) -> Any:
        """The sampler's training state at step 0 (None when it keeps none)."""
        return None

    def updated_state(
        self, state: Any, params: Params, step: jnp.ndarray, key: jax.Array, config: Config
    ) -> Any:
        """The state as step `step` trains with it (traced; key is the step's own)."""
        return state

    def state_stats(self, state: Any) -> dict[str, jnp.ndarray]:
        """Statistics of the state, logged with the step's."""
        return {}

    # Training.

    def sizing_samples_per_ray(self, config: Config) -> int:
        """The samples per ray that training groups, render groups and memory are sized
        for (not --samples_per_ray, the occupancy sampler's budget, nor the evaluations a
        ray costs: evaluations_per_ray)."""
        raise NotImplementedError

    def draws(
        self, key: jax.Array, batch: int, num_groups: int, config: Config, step: jax.Array
    ) -> Draws:
        """The step's randomness, drawn for the whole batch up front. step: the train
        step's number (scalar int32), for what changes with it (the proposal sampler's
        annealing)."""
        raise NotImplementedError

    def group_loss(
        self, params: Params, state: Any, group: Group, config: Config, batch: int
    ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray]]:
        """One group's loss (differentiated; the group's share of the batch's, summed
        over groups) and its statistics {name in self.sums: scalar}. batch: the rays of
        the whole batch."""
        raise NotImplementedError

    def finish(
        self, sums: dict[str, jnp.ndarray], grads: Params, batch: int
    ) -> tuple[jnp.ndarray, dict[str, jnp.ndarray], Params]:
        """The batch's loss, statistics (COMMON_STATISTICS and those of `statistics`
        that state_stats does not give) and gradients, from the summed group statistics
        and gradients."""
        raise NotImplementedError

    # Rendering.

    def render_chunk(
        self, params: Params, state: Any, rays: Rays, config: Config, mesh: Mesh | None
    ) -> dict[str, jnp.ndarray]:
        """A chunk of rays [chunk] rendered deterministically (traced inside jit):
        {"rgb" [chunk, 3], "depth", "disparity", "acc" [chunk], and "samples" [chunk]
        int32 where the evaluations differ from ray to ray}."""
        raise NotImplementedError

    def chunk_limits(self, budget: int, config: Config, num_devices: int) -> tuple[int, int]:
        """(multiple, largest): render chunks are multiples of `multiple` rays, and at
        most `largest` fit in `budget` bytes. This default is for samplers whose rays all
        take samples_per_ray samples, rendered by render_in_groups."""
        samples = self.sizing_samples_per_ray(config)
        group = render_group_size(self, grouping.MAX_AUTO_CHUNK, config, num_devices)
        if group < grouping.MAX_AUTO_CHUNK:  # Grouped (CPU): one group's activations at a time.
            return group, (budget - group * samples * render_sample_bytes(config)) // RAY_IO_BYTES
        # The whole chunk at once: every ray holds its samples' activations.
        return num_devices, budget // (samples * render_sample_bytes(config) + RAY_IO_BYTES)

    def evaluations_per_ray(self, image: dict[str, np.ndarray], config: Config) -> np.ndarray:
        """Network evaluations each ray of a rendered image cost (render_image's dict)."""
        if "samples" in image:
            return image["samples"]
        return np.full(image["acc"].shape, self.sizing_samples_per_ray(config), np.int32)

    def step_evaluations_per_ray(self, stats: dict, config: Config) -> float:
        """Network evaluations per ray of a train step, from its statistics."""
        return float(stats["samples_per_ray"])


def group_size(sampler: Sampler, batch: int, config: Config, num_devices: int = 1) -> int:
    """Rays per group of a training batch of `batch` rays (grouping.group_size, at the
    sampler's samples per ray)."""
    return grouping.group_size(batch, config, sampler.sizing_samples_per_ray(config), num_devices)


def render_group_size(sampler: Sampler, batch: int, config: Config, num_devices: int = 1) -> int:
    """Rays per group of a render chunk of `batch` rays (grouping.group_size, at the
    sampler's cpu_render_samples_per_group samples a group on a CPU). How rays are
    grouped in a render changes the speed and the float rounding, nothing else."""
    return grouping.group_size(
        batch, config, sampler.sizing_samples_per_ray(config), num_devices,
        sampler.cpu_render_samples_per_group,
    )  # fmt: skip


def render_in_groups(
    sampler: Sampler, render_group: Any, rays: Rays, config: Config, mesh: Mesh | None
) -> dict[str, jnp.ndarray]:
    """render_group (rays [group] -> outputs) over a chunk of the sampler's rays, group
    after group (render_group_size): one group's activations at a time stay in cache."""
    num_devices = 1 if mesh is None else mesh.size
    batch = rays.origins.shape[0]
    num_groups = batch // render_group_size(sampler, batch, config, num_devices)
    if num_groups == 1:
        return render_group(rays)
    groups = grouping.to_groups(rays, num_groups, mesh)
    return grouping.from_groups(jax.lax.map(render_group, groups))
