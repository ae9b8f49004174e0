"""A batch of rays run group by group: how large a group is, and the batch split into
groups and put back together."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from jaxnerf import devices
from jaxnerf.config import Config

# Samples evaluated together in one group on a CPU: a 256-wide activation of this
# many samples (12 MiB) stays in the last-level cache, and the weight-gradient matmuls
# still see a long contraction: 64 paper rays (192 samples each) per group, against a
# whole batch whose activations spill to memory (docs/performance.md, what bounds a step).
CPU_SAMPLES_PER_GROUP = 12288


def group_size(
    batch: int,
    config: Config,
    samples_per_ray: int,
    num_devices: int = 1,
    cpu_samples_per_group: int = CPU_SAMPLES_PER_GROUP,
) -> int:
    """Rays per group when `batch` rays are processed group by group.

    config.group_rays, or when it is 0: on a CPU about cpu_samples_per_group samples
    per group (of samples_per_ray each); elsewhere the whole batch. The result divides
    the batch and is a multiple of num_devices (each group is split over the devices).
    """
    target = config.group_rays
    if target == 0:
        if jax.default_backend() != "cpu":
            return batch
        target = max(1, cpu_samples_per_group // samples_per_ray)
    target = max(target, num_devices)
    fits = [g for g in range(num_devices, min(target, batch) + 1, num_devices) if batch % g == 0]
    return max(fits) if fits else batch


def to_groups(tree: Any, num_groups: int, mesh: Mesh | None = None) -> Any:
    """[batch, ...] arrays -> [num_groups, batch / num_groups, ...]; group i holds rays
    i, i + num_groups, i + 2 num_groups, ...

    Strided, not contiguous: rays split over a mesh by blocks then keep their devices
    (every group is split over all devices), so scanning over groups moves no data.
    """

    def split(x: jnp.ndarray) -> jnp.ndarray:
        grouped = jnp.swapaxes(x.reshape(-1, num_groups, *x.shape[1:]), 0, 1)
        if mesh is not None:
            grouped = devices.constrain_groups(grouped, mesh)
        return grouped

    return jax.tree.map(split, tree)


def from_groups(tree: Any) -> Any:
    """The inverse of to_groups: [num_groups, group, ...] -> [batch, ...]."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1).reshape(-1, *x.shape[2:]), tree)


# At most this many rays per render chunk: an image of more rays is still split, so
# that no single call holds the device for long.
MAX_AUTO_CHUNK = 65536
