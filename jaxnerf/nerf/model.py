"""The coarse-to-fine forward pass over a batch of rays (the networks: networks.py), the
occupancy sampler's fields, queries of density and colour, and chunked rendering."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.nerf import encoding, networks, ray_marching, sampling, volume_rendering
from jaxnerf.nerf.networks import Params, make_mlp, point_inputs, viewdir_inputs
from jaxnerf.nerf.rays import Rays

# Samples evaluated together in one group on a CPU: a 256-wide activation of this
# many samples (12 MiB) stays in the last-level cache, and the weight-gradient matmuls
# still see a long contraction: 64 paper rays (192 samples each) per group, against a
# whole batch whose activations spill to memory (docs/performance.md, what bounds a step).
CPU_SAMPLES_PER_GROUP = 12288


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

    params: from init_params.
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


def _packed_points(
    rays: Rays, ray_index: jnp.ndarray, t: jnp.ndarray, config: Config
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Rows [S] of packed samples (unused slots clipped) and their points as the network
    takes them (point_inputs): [S, dx]."""
    rows = jnp.minimum(ray_index, rays.origins.shape[0] - 1)
    points = rays.origins[rows] + t[:, None] * rays.directions[rows]
    return rows, point_inputs(points, config)


def packed_field(params: Params, rays: Rays, config: Config) -> ray_marching.Field:
    """The occupancy sampler's network as a function of packed samples of `rays`.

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


# Points per call of the density network in grid updates (bounds their memory).
_DENSITY_QUERY_CHUNK = 16384


def density_at(params: Params, points: jnp.ndarray, config: Config) -> jnp.ndarray:
    """The network's density (ReLU, no noise) at points [n, 3] -> [n] float32, in chunks.

    Non-finite values (a diverging network) read as 0, so they cannot poison the grid.
    """
    mlp = make_mlp(config)
    count = points.shape[0]
    chunk = min(count, _DENSITY_QUERY_CHUNK)
    padded = -(-count // chunk) * chunk
    points = jnp.concatenate([points, jnp.zeros((padded - count, 3), points.dtype)])

    def query(piece: jnp.ndarray) -> jnp.ndarray:
        enc = point_inputs(piece, config)
        raw = mlp.apply({"params": params}, enc[:, None, :], None, density_only=True)
        return volume_rendering.density_from_raw(raw[:, 0])

    density = jax.lax.map(query, points.reshape(-1, chunk, 3)).reshape(-1)[:count]
    return jnp.where(jnp.isfinite(density), density, 0.0)


@functools.partial(jax.jit, static_argnames=("config",))
def color_at(
    params: Params, points: jnp.ndarray, directions: jnp.ndarray, config: Config
) -> jnp.ndarray:
    """The network's colour (after the sigmoid) at points seen along directions, in chunks.

    params: one network's parameters (e.g. init_params(...)["fine"]).
    points: [n, 3] float32 positions; directions: [n, 3] float32 unit view directions
      (the way a ray through the point travels; unused without use_viewdirs).
    config: a for_compile() config (static).
    Returns: [n, 3] float32 rgb in [0, 1]; non-finite values read as 0.
    """
    mlp = make_mlp(config)
    count = points.shape[0]
    chunk = min(count, _DENSITY_QUERY_CHUNK)
    padding = -(-count // chunk) * chunk - count
    points = jnp.concatenate([points, jnp.zeros((padding, 3), points.dtype)])
    directions = jnp.concatenate([directions, jnp.zeros((padding, 3), directions.dtype)])

    def query(piece: tuple[jnp.ndarray, jnp.ndarray]) -> jnp.ndarray:
        enc = point_inputs(piece[0], config)
        dirs_enc = None
        if config.use_viewdirs:
            dirs_enc = viewdir_inputs(piece[1], config)
        raw_rgb, _ = mlp.apply({"params": params}, enc[:, None, :], dirs_enc)
        return jax.nn.sigmoid(raw_rgb[:, 0])

    pieces = (points.reshape(-1, chunk, 3), directions.reshape(-1, chunk, 3))
    rgb = jax.lax.map(query, pieces).reshape(-1, 3)[:count]
    return jnp.where(jnp.isfinite(rgb), rgb, 0.0)


def samples_per_ray(config: Config) -> int:
    """Network evaluations per ray a training batch is sized for (for grouping and
    memory): coarse + fine samples, or the occupancy sampler's budget."""
    if config.sampler == "occupancy":
        return config.samples_per_ray
    return config.num_coarse_samples + config.num_fine_samples


def group_size(batch: int, config: Config, num_devices: int = 1) -> int:
    """Rays per group when `batch` rays are processed group by group.

    config.group_rays, or when it is 0: on a CPU about CPU_SAMPLES_PER_GROUP samples
    per group; elsewhere the whole batch. The result divides the batch and is a
    multiple of num_devices (each group is split over the devices).
    """
    target = config.group_rays
    if target == 0:
        if jax.default_backend() != "cpu":
            return batch
        target = max(1, CPU_SAMPLES_PER_GROUP // samples_per_ray(config))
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


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def render_chunk(
    params: Params,
    rays: Rays,
    config: Config,
    mesh: Mesh | None = None,
    occupied: jnp.ndarray | None = None,
) -> tuple[jnp.ndarray, ...]:
    """Renders one chunk of rays, jitted (render_image calls it chunk after chunk).

    rays: Rays [chunk, 3] each (split along rays over `mesh` when given, chunk a
      multiple of its size). config: a for_rendering() config (static).
    occupied: the grid's occupancy [res, res, res] bool, for the occupancy sampler.
    Returns: (rgb [chunk, 3], depth, disparity, acc [chunk]) of the final pass, and
      with the occupancy sampler also the network evaluations per ray [chunk] int32;
      replicated over the mesh's devices when one is given.
    """
    if config.sampler == "occupancy":
        field = packed_field(params["field"], rays, config)
        result = ray_marching.render_rounds(field, rays, occupied, config)
        outputs = (result.rgb, result.depth, result.disparity, result.acc, result.num_samples)
        if mesh is not None:
            outputs = devices.constrain_replicated(outputs, mesh)
        return outputs
    num_devices = 1 if mesh is None else mesh.size
    num_groups = rays.origins.shape[0] // group_size(rays.origins.shape[0], config, num_devices)

    def render_group(group_rays: Rays) -> tuple[jnp.ndarray, ...]:
        result = render_rays(params, group_rays, config)[-1]
        return result.rgb, result.depth, result.disparity, result.acc

    if num_groups == 1:
        outputs = render_group(rays)
    else:  # One group after another: its activations stay in cache.
        outputs = from_groups(jax.lax.map(render_group, to_groups(rays, num_groups, mesh)))
    if mesh is not None:  # Gathered onto every device, so every process holds the image.
        outputs = devices.constrain_replicated(outputs, mesh)
    return outputs


# Rendering may use this fraction of the memory free when it starts.
_RENDER_MEMORY_FRACTION = 0.25
# At most this many rays per chunk: an image of more rays is still split, so that no
# single call holds the device for long.
MAX_AUTO_CHUNK = 65536


def free_memory_bytes(device: jax.Device | None = None) -> int:
    """Memory free for new buffers: the accelerator's own, or the host's on a CPU."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 4 << 30  # No way to ask: assume a modest machine.


# Bytes each ray of a chunk holds whatever the grouping: its inputs, its outputs and
# their host copies.
_RAY_IO_BYTES = 4 * 32


def render_sample_bytes(config: Config) -> int:
    """An upper estimate of the renderer's memory per sample (forward pass only): a
    few activations of the widest layer and the encoded input (with the hash encoding,
    the 8 corners' rows, weights and features of every level)."""
    encoded = encoding.encoded_size(3, config.num_freqs_xyz, config.include_input)
    if config.encoding == "hash":
        encoded = 8 * config.hash_levels * (2 + config.hash_features_per_level)
    return 4 * (4 * max(config.net_width, config.net_width_viewdirs) + 2 * encoded + 16)


def auto_chunk(num_rays: int, config: Config, num_devices: int = 1) -> int:
    """Rays per render chunk, chosen from the free memory, for images of num_rays rays.

    The chunk is as large as a quarter of the free memory allows (at most
    MAX_AUTO_CHUNK), a multiple of the group size and of num_devices, then evened out
    so that an image takes the fewest chunks with the least padding. The same image
    size always gives the same chunk, so the renderer compiles once per size.
    """
    budget = int(free_memory_bytes() * _RENDER_MEMORY_FRACTION)
    samples = config.num_coarse_samples + config.num_fine_samples
    group = group_size(MAX_AUTO_CHUNK, config, num_devices)
    if config.sampler == "occupancy":
        # The march of every ray is held at once (distances, masks, its step table);
        # a round's samples are bounded by marching.RENDER_ROUND_SAMPLES.
        group = num_devices
        rounds = ray_marching.RENDER_ROUND_SAMPLES * render_sample_bytes(config)
        per_ray = 24 * ray_marching.num_march_steps(config) + _RAY_IO_BYTES
        largest = (budget - rounds) // per_ray
    elif group < MAX_AUTO_CHUNK:  # Grouped (CPU): one group's activations at a time.
        largest = (budget - group * samples * render_sample_bytes(config)) // _RAY_IO_BYTES
    else:  # The whole chunk at once: every ray holds its samples' activations.
        group = num_devices
        largest = budget // (samples * render_sample_bytes(config) + _RAY_IO_BYTES)
    largest = max(group, min(MAX_AUTO_CHUNK, largest) // group * group)
    num_chunks = -(-num_rays // largest)
    per_chunk = -(-num_rays // num_chunks)
    return -(-per_chunk // group) * group


def render_image(
    params: Params,
    rays: Rays,
    config: Config,
    chunk: int = 0,
    mesh: Mesh | None = None,
    grid: Any = None,
) -> dict[str, np.ndarray]:
    """Renders rays of any leading shape deterministically, chunk rays at a time.

    Every chunk has the same shape (the last is padded), so the renderer compiles
    once per chunk size, whatever the image count; inside a chunk the rays are
    rendered group by group (group_size).

    rays: Rays with leading shape [...] (e.g. [height, width]), the same on every
      process.
    chunk: rays per chunk; 0: auto_chunk (from the free memory).
    mesh: None: render on the default device. Else each chunk is split along rays
      over the mesh's devices (chunk must divide by their count) and gathered.
    grid: the run's grid.OccupancyGrid (train state), needed by the occupancy sampler.
    Returns: {"rgb": [..., 3], "depth": [...], "disparity": [...], "acc": [...]}
      numpy float32 arrays of the final (fine, or coarse when there is none) pass;
      with the occupancy sampler also "samples" [...] int32, the network evaluations
      spent on each ray.
    """
    occupied = None
    if config.sampler == "occupancy":
        if grid is None:
            raise ValueError("The occupancy sampler renders with the run's grid: pass grid=.")
        occupied = grid.occupied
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
        params = devices.replicate(params, mesh)
        if occupied is not None:
            occupied = devices.replicate(occupied, mesh)
    for start in range(0, num_rays + padding, chunk):
        piece = Rays(*(x[start : start + chunk] for x in flat))
        if mesh is not None:
            piece = devices.shard_rows(piece, mesh)
        outputs.append(
            jax.device_get(render_chunk(params, piece, compile_config, mesh, occupied))
        )
    parts = [np.concatenate(pieces)[:num_rays] for pieces in zip(*outputs, strict=True)]
    image = {
        "rgb": parts[0].reshape(*shape, 3),
        "depth": parts[1].reshape(shape),
        "disparity": parts[2].reshape(shape),
        "acc": parts[3].reshape(shape),
    }
    if len(parts) > 4:
        image["samples"] = parts[4].reshape(shape)
    return image
