"""A trained model rendered: an image's rays chunk after chunk through its sampler
(samplers/), each chunk one jitted program."""

from __future__ import annotations

import functools
from typing import Any

import flax
import jax
import numpy as np
from jax.sharding import Mesh

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.nerf import grouping
from jaxnerf.nerf.networks import Params
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers.registry import sampler_for


@flax.struct.dataclass
class TrainedModel:
    """What rendering needs of a run: its parameters and its sampler's state (None, or
    e.g. the occupancy grid), as the train state holds them."""

    params: Params
    sampler_state: Any = None


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def render_chunk(
    trained: TrainedModel, rays: Rays, config: Config, mesh: Mesh | None = None
) -> dict[str, jax.Array]:
    """Renders one chunk of rays, jitted (render_image calls it chunk after chunk).

    rays: Rays [chunk, 3] each (split along rays over `mesh` when given, chunk a
      multiple of its size). config: a for_rendering() config (static).
    Returns: {"rgb" [chunk, 3], "depth", "disparity", "acc" [chunk]} of the final pass,
      and "samples" [chunk] int32 (network evaluations per ray) where the sampler's
      evaluations differ from ray to ray; replicated over the mesh's devices when one
      is given.
    """
    sampler = sampler_for(config)
    outputs = sampler.render_chunk(trained.params, trained.sampler_state, rays, config, mesh)
    if mesh is not None:  # Gathered onto every device, so every process holds the image.
        outputs = devices.constrain_replicated(outputs, mesh)
    return outputs


# Rendering may use this fraction of the memory free when it starts.
_RENDER_MEMORY_FRACTION = 0.25


def auto_chunk(num_rays: int, config: Config, num_devices: int = 1) -> int:
    """Rays per render chunk, chosen from the free memory, for images of num_rays rays.

    The chunk is as large as a quarter of the free memory allows (at most
    grouping.MAX_AUTO_CHUNK), a multiple of the sampler's group and of num_devices,
    then evened out so that an image takes the fewest chunks with the least padding.
    The same image size always gives the same chunk, so the renderer compiles once per
    size.
    """
    budget = int(devices.free_memory_bytes() * _RENDER_MEMORY_FRACTION)
    group, largest = sampler_for(config).chunk_limits(budget, config, num_devices)
    largest = max(group, min(grouping.MAX_AUTO_CHUNK, largest) // group * group)
    num_chunks = -(-num_rays // largest)
    per_chunk = -(-num_rays // num_chunks)
    return -(-per_chunk // group) * group


def render_image(
    trained: TrainedModel,
    rays: Rays,
    config: Config,
    chunk: int = 0,
    mesh: Mesh | None = None,
) -> dict[str, np.ndarray]:
    """Renders rays of any leading shape deterministically, chunk rays at a time.

    Every chunk has the same shape (the last is padded), so the renderer compiles
    once per chunk size, whatever the image count; inside a chunk the sampler renders
    the rays group by group.

    trained: the run's parameters and sampler state.
    rays: Rays with leading shape [...] (e.g. [height, width]), the same on every
      process.
    chunk: rays per chunk; 0: auto_chunk (from the free memory).
    mesh: None: render on the default device. Else each chunk is split along rays
      over the mesh's devices (chunk must divide by their count) and gathered.
    Returns: {"rgb": [..., 3], "depth": [...], "disparity": [...], "acc": [...]}
      numpy float32 arrays of the final (fine, or coarse when there is none) pass;
      with a sampler whose cost differs from ray to ray (the occupancy sampler) also
      "samples" [...] int32, the network evaluations spent on each ray.
    """
    shape = rays.origins.shape[:-1]
    flat = jax.tree.map(lambda x: np.asarray(x).reshape(-1, x.shape[-1]), rays)
    num_rays = flat.origins.shape[0]
    if chunk == 0:
        chunk = auto_chunk(num_rays, config, 1 if mesh is None else mesh.size)
    padding = (-num_rays) % chunk
    if padding:
        flat = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], padding, 0)]), flat)
    outputs = []
    compile_config = config.for_rendering()
    if mesh is not None:
        devices.check_divides("chunk", chunk, mesh)
        trained = devices.replicate(trained, mesh)
    for start in range(0, num_rays + padding, chunk):
        piece = Rays(*(x[start : start + chunk] for x in flat))
        if mesh is not None:
            piece = devices.shard_rows(piece, mesh)
        outputs.append(jax.device_get(render_chunk(trained, piece, compile_config, mesh)))
    image = {}
    for name in outputs[0]:
        whole = np.concatenate([part[name] for part in outputs])[:num_rays]
        image[name] = whole.reshape(*shape, *whole.shape[1:])
    return image
