"""Data parallelism over every device of every process, with jax.sharding.

One code path for one device and many: a 1-D Mesh over all devices (axis "rays"),
the training rays and each ray batch split along it, the parameters and Adam's
moments replicated. XLA's partitioner turns the mean over the batch into
per-device partial sums and an all-reduce of the gradients.

The global batch does not depend on the device or process count. Step k draws
batch_size indices uniformly from all R training rays with the key of (seed, k),
exactly as a single device does. The rays themselves are spread over the devices
(each process holds only the rays of its own share of the images), and XLA
partitions the gather of the batch from that sharded store into local gathers and
one all-reduce of the batch's rays (batch_size x 12 floats, not the store). So a run
on N devices or P processes trains on the same rays with the same random samples
as one device does, and differs from it only in the order of float sums.

Apart from `initialize`, `any_process` and `quiet_unless_main_process`, nothing
here does I/O; the apps call these.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxnerf import datasets
from jaxnerf import rays as rays_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, DataError

RAYS_AXIS = "rays"


def initialize(config: Config) -> None:
    """Joins a multi-process run when --coordinator_address asks for one.

    Must run before anything touches a jax device. 'auto' lets jax detect the
    cluster (SLURM, Open MPI, ...); num_processes 0 and process_id -1 are left to
    that detection. CPU processes talk through gloo (jax's default on CPU).
    """
    address = config.coordinator_address
    if not address or jax.distributed.is_initialized():
        return
    kwargs: dict[str, Any] = {
        "num_processes": config.num_processes or None,
        "process_id": None if config.process_id < 0 else config.process_id,
    }
    if address != "auto":
        kwargs["coordinator_address"] = address
    try:
        jax.distributed.initialize(**kwargs)
    except (ValueError, RuntimeError, TypeError) as e:
        raise ConfigError(
            f"Could not start the multi-process run (--coordinator_address={address}, "
            f"--num_processes={config.num_processes}, --process_id={config.process_id}): {e}. "
            "Start one command per process with the same address and process count and a "
            "distinct --process_id, process 0 on the coordinator's host."
        ) from None


def is_main_process() -> bool:
    """Process 0 prints, writes logs, config.json and evaluation files."""
    return jax.process_index() == 0


def quiet_unless_main_process() -> None:
    """Sends the progress lines of processes other than 0 to /dev/null (errors stay)."""
    if not is_main_process():
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (lives as long as the process)


def any_process(flag: bool) -> bool:
    """Whether flag is true on some process (all processes must call it together)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag, np.int32))))


def device_mesh(devices: list[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over the devices (default: all of every process), process-major.

    Ordering by process keeps each process's devices, and so its rows of a
    ray-sharded array, contiguous.
    """
    devices = jax.devices() if devices is None else devices
    ordered = sorted(devices, key=lambda d: (d.process_index, d.id))
    return Mesh(np.array(ordered), (RAYS_AXIS,))


def describe(mesh: Mesh) -> str:
    processes = len({d.process_index for d in mesh.devices.flat})
    return f"{mesh.size} {mesh.devices.flat[0].platform} device(s) in {processes} process(es)"


def check_divides(flag: str, value: int, mesh: Mesh) -> None:
    """Raises ConfigError unless the rays of a batch (or chunk) split evenly."""
    if value % mesh.size:
        lower = value // mesh.size * mesh.size
        higher = lower + mesh.size
        raise ConfigError(
            f"--{flag}={value} does not divide by the {describe(mesh)}: every device takes an "
            f"equal share of the rays. Use a multiple of {mesh.size}, e.g. "
            f"--{flag}={lower or higher} or --{flag}={higher}."
        )


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def by_rays(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(RAYS_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Copies every leaf (the same value on every process) onto every mesh device."""
    sharding = replicated(mesh)

    def put(x):
        if isinstance(x, jax.Array) and x.sharding.is_equivalent_to(sharding, x.ndim):
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])

    return jax.tree.map(put, tree)


def shard_rows(tree: Any, mesh: Mesh) -> Any:
    """Splits host arrays [rows, ...] (the same on every process) along rows over the mesh."""
    sharding = by_rays(mesh)

    def put(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])

    return jax.tree.map(put, tree)


@dataclasses.dataclass(frozen=True)
class RayLayout:
    """Where ray u of the global order (image after image, pixels row-major) is stored.

    Process p holds the rays of its images [image_starts[p], image_starts[p + 1]) in
    the slots [p * slots_per_process, (p + 1) * slots_per_process) of the sharded
    store, padded at the end so that every device holds as many slots. Hashable: the
    train step takes it as a static argument.

    mesh: the devices the store and the batches are split over.
    num_rays: R, the training rays of all images (batches draw from [0, R)).
    rays_per_image: height * width.
    image_offsets: slot of ray u = u + image_offsets[u // rays_per_image]; None
      when the slot of ray u is u (one process, or shares without padding).
    """

    mesh: Mesh
    num_rays: int
    rays_per_image: int
    image_offsets: tuple[int, ...] | None = None

    def slots(self, index: jnp.ndarray) -> jnp.ndarray:
        """[batch] int32 ray indices in [0, num_rays) -> their [batch] slots in the store."""
        if self.image_offsets is None:
            return index
        offsets = jnp.asarray(self.image_offsets, jnp.int32)
        return index + offsets[index // self.rays_per_image]


def image_shares(num_images: int, num_processes: int) -> list[int]:
    """[num_processes + 1] boundaries: process p reads images [s[p], s[p + 1])."""
    return [num_images * p // num_processes for p in range(num_processes + 1)]


def layout_for(
    mesh: Mesh, num_images: int, rays_per_image: int
) -> tuple[RayLayout, list[int], int]:
    """The layout of num_images images split over the mesh's processes.

    Returns: (layout, image share boundaries, slots per process).
    """
    num_processes, devices_per_process = _processes(mesh)
    if num_images < num_processes:
        raise DataError(
            f"The training split has {num_images} images, fewer than the {num_processes} "
            "processes: each process reads a share of whole images. Use fewer processes."
        )
    starts = image_shares(num_images, num_processes)
    most_rays = max(b - a for a, b in zip(starts[:-1], starts[1:], strict=True)) * rays_per_image
    slots_per_process = math.ceil(most_rays / devices_per_process) * devices_per_process
    offsets = [
        p * slots_per_process - starts[p] * rays_per_image
        for p in range(num_processes)
        for _ in range(starts[p], starts[p + 1])
    ]
    identity = not any(offsets)
    layout = RayLayout(
        mesh, num_images * rays_per_image, rays_per_image, None if identity else tuple(offsets)
    )
    return layout, starts, slots_per_process


def _processes(mesh: Mesh) -> tuple[int, int]:
    """(process count, devices per process) of the mesh; equal shares are required."""
    process_of = [d.process_index for d in mesh.devices.flat]
    processes = sorted(set(process_of))
    if processes != list(range(len(processes))):
        raise ConfigError(f"The mesh must span processes 0..P-1, got {processes}.")
    devices_per_process = mesh.size // len(processes)
    if any(process_of.count(p) != devices_per_process for p in processes):
        raise ConfigError(f"Every process must bring as many devices ({describe(mesh)}).")
    return len(processes), devices_per_process


def _store(local: np.ndarray, mesh: Mesh, slots_per_process: int) -> jax.Array:
    """This process's rows, padded to slots_per_process, as its part of the global store."""
    num_processes, _ = _processes(mesh)
    padded = np.zeros((slots_per_process, *local.shape[1:]), local.dtype)
    padded[: len(local)] = local
    shape = (num_processes * slots_per_process, *local.shape[1:])
    sharding = by_rays(mesh)
    first = jax.process_index() * slots_per_process
    pieces = []
    for device, index in sharding.addressable_devices_indices_map(shape).items():
        rows = range(shape[0])[index[0]]
        pieces.append(jax.device_put(padded[rows.start - first : rows.stop - first], device))
    return jax.make_array_from_single_device_arrays(shape, sharding, pieces)


def load_train_rays(
    config: Config, mesh: Mesh
) -> tuple[rays_lib.Rays, jax.Array, RayLayout, datasets.SceneSplit]:
    """Reads this process's share of the training images into the sharded ray store.

    Returns: (Rays [slots, 3] each and pixels [slots, 3], global arrays split along
      rays over the mesh; the layout; this process's SceneSplit, for reports).
    """
    num_processes, _ = _processes(mesh)
    position = jax.process_index()
    num_images = datasets.count_images(config, "train")
    if num_images < num_processes:
        layout_for(mesh, num_images, 1)  # Raises the error that explains it.
    # The share boundaries depend on the image count alone; the image size is read.
    starts = image_shares(num_images, num_processes)
    split = datasets.load_split(config, "train", (starts[position], starts[position + 1]))
    rays_per_image = split.height * split.width
    if num_processes > 1:
        sizes = multihost_utils.process_allgather(np.asarray(rays_per_image))
        if len(set(np.asarray(sizes).tolist())) != 1:
            raise DataError(
                f"The processes read training images of different sizes ({sizes.tolist()} "
                f"pixels); every host needs the same copy of {config.data_dir}."
            )
    layout, _, slots_per_process = layout_for(mesh, num_images, rays_per_image)
    rays, pixels = datasets.split_rays(split, config)
    store_rays = rays_lib.Rays(*(_store(x, mesh, slots_per_process) for x in rays))
    return store_rays, _store(pixels, mesh, slots_per_process), layout, split


def gather_batch(
    all_rays: rays_lib.Rays, all_pixels: jnp.ndarray, index: jnp.ndarray, layout: RayLayout
) -> tuple[rays_lib.Rays, jnp.ndarray]:
    """The batch of rays [batch] at global indices, split along rays over the mesh.

    Traced inside the train step. all_rays, all_pixels: the store [slots, 3];
    index: [batch] int32 in [0, layout.num_rays).
    """
    slots = layout.slots(index)
    sharding = by_rays(layout.mesh)

    def take(x):
        return jax.lax.with_sharding_constraint(x[slots], sharding)

    return jax.tree.map(take, all_rays), take(all_pixels)


def constrain_groups(x: jnp.ndarray, mesh: Mesh) -> jnp.ndarray:
    """Traced: [num_groups, group, ...] split along its second (rays) axis."""
    spec = P(None, RAYS_AXIS, *([None] * (x.ndim - 2)))
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def constrain_replicated(tree: Any, mesh: Mesh) -> Any:
    """Traced: every leaf replicated on the mesh (parameters, moments, scalars)."""
    return jax.lax.with_sharding_constraint(tree, replicated(mesh))
