"""The occupancy sampler's forward passes: rays marched through the occupancy grid,
their occupied steps evaluated packed into fixed budgets, then composited.

Each ray is clipped to the grid's box (and to [near, far]) and marched in uniform
steps of one world length (jittered by one draw per ray in training); a step counts
when its point lies in an occupied cell. Static shapes throughout: a ray has at most
march_steps + 1 steps inside the box (no chord is longer than its diagonal), the kept
steps are compacted into a budget (sampling.pack_samples), and the network sees only
that budget, whatever the scene.

- train_pass: one pass over a batch with a budget of samples_per_ray per ray on
  average; rays whose steps do not fit sit the step out (their `fits` is False).
  With max_samples_per_ray, rays with more kept steps are thinned first
  (sampling.thin_kept_steps), a coarser quadrature of the same chord.
- render_rounds: rendering in rounds of a fixed budget inside a lax.while_loop; each
  round evaluates the kept steps of the next occupied block of `window` march steps
  of the rays still open, and a ray closes once its transmittance falls below
  EARLY_STOP_TRANSMITTANCE.

The network reaches this module as a `field` function of packed samples, so nothing
here knows about parameters (jaxnerf/nerf/model.py builds the field).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxnerf.config import Config
from jaxnerf.nerf import contraction, sampling, volume_rendering
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf.rays import Rays

# (ray_index [S] int32, t [S] float32) -> (rgb [S, 3] in [0, 1], raw density [S]);
# ray_index may hold num_rays for unused slots (the field clips it).
Field = Callable[[jnp.ndarray, jnp.ndarray], tuple[jnp.ndarray, jnp.ndarray]]
# The same for the raw density alone (the network's trunk, no colour branch).
DensityField = Callable[[jnp.ndarray, jnp.ndarray], jnp.ndarray]

# A ray stops being evaluated once this little light gets through (rendering only).
EARLY_STOP_TRANSMITTANCE = 1e-4
_STOP_OPTICAL_DEPTH = -math.log(EARLY_STOP_TRANSMITTANCE)
# March steps per block; a rendering round evaluates one block of each open ray.
# Samples evaluated per rendering round (fewer for small chunks). Shorter blocks waste
# fewer evaluations past the point where a ray stops, smaller rounds keep the layers'
# activations in cache, and both add rounds; the values were chosen by timing renders
# of a trained lego run (experiments/benchmark.py times renders; docs/performance.md).
# The last rounds of a view are part full, so a round is evaluated in pieces up to
# its last used slot, which lets rounds be large (fewer of them) at no cost.
RENDER_WINDOW = 8
RENDER_ROUND_SAMPLES = 32768
RENDER_PIECE_SAMPLES = 4096


class Marched(NamedTuple):
    """The march of a batch of rays: step k of ray i lies at distance
    t_start[i] + (k + offset[i]) * step_t[i] (sampling.march_distances), or with scene
    contraction at contraction.spacing_to_t of that position s in [0, 1].

    t_start: [batch] float32, where each ray enters the marched interval (0 in s).
    step_t: [batch] float32, one step in units of t (or of s).
    offset: [batch] float32, the jitter in [0, 1) of each ray's steps (0.5: midpoints).
    keep: [batch, num_steps] bool, steps inside the interval and in an occupied cell.
    step_length: python float, the world length of one step (uniform steps).
    warp: None for uniform steps in t; with scene contraction the config whose
      spacing_to_t maps s to t, and each ray's direction length [batch] (world
      lengths of steps, which then grow with distance: step_lengths).

    The distances are not stored: a render's march holds 15 million steps, and
    writing them out (then padding them into blocks) took as long as finding them.
    """

    t_start: jnp.ndarray
    step_t: jnp.ndarray
    offset: jnp.ndarray
    keep: jnp.ndarray
    step_length: float
    warp: tuple[Config, jnp.ndarray] | None = None


def num_march_steps(config: Config) -> int:
    """Steps per ray: no chord of the box is longer than march_steps steps."""
    return config.march_steps + 1


def march(
    rays: Rays,
    occupied: jnp.ndarray,
    config: Config,
    jitter: jnp.ndarray | None,
    num_steps: int | None = None,
) -> Marched:
    """Marches rays [batch] through the grid.

    occupied: [R^3] bool (grid.OccupancyGrid.occupied, flat).
    jitter: [batch] uniform draws in [0, 1) (training) or None (step midpoints).
    num_steps: steps per ray, at least num_march_steps(config) (the default); steps
      past the box are never kept.
    """
    box = config.grid_bounds
    resolution = round(occupied.size ** (1 / 3))
    num_steps = num_march_steps(config) if num_steps is None else num_steps
    step_length = grid_lib.march_step(box, config.march_steps)
    if config.scene_contraction:
        return _contracted_march(rays, occupied, config, jitter, num_steps, step_length)
    t_enter, t_exit = grid_lib.ray_box_interval(rays.origins, rays.directions, box)
    t_start = jnp.maximum(t_enter, config.near)
    t_end = jnp.minimum(t_exit, config.far)
    step_t = step_length / jnp.linalg.norm(rays.directions, axis=-1)
    offset = jnp.full(t_start.shape, 0.5, jnp.float32) if jitter is None else jitter
    # Steps k inside [t_start, t_end) are those with k + offset < (t_end - t_start) /
    # step_t: one count per ray, not a test per step (that, and the box test per
    # step, made the render's march markedly slower). A miss (t_end <= t_start, or nan)
    # counts 0; a point rounded just outside the box reads its nearest cell.
    inside = jnp.ceil((t_end - t_start) / step_t - offset)
    inside = jnp.clip(jnp.where(jnp.isnan(inside), 0.0, inside), 0, num_steps).astype(jnp.int32)
    t_vals = sampling.march_distances(t_start, step_t, num_steps, offset)
    points = tuple(
        rays.origins[:, axis, None] + t_vals * rays.directions[:, axis, None] for axis in range(3)
    )
    cell = grid_lib.cell_of(points, box, resolution)
    steps = jnp.arange(num_steps, dtype=jnp.int32)[None, :]
    keep = (steps < inside[:, None]) & occupied.reshape(-1)[cell]
    return Marched(t_start, step_t, offset, keep, step_length)


def _contracted_march(
    rays: Rays, occupied: jnp.ndarray, config: Config, jitter: jnp.ndarray | None,
    num_steps: int, step_length: float,
) -> Marched:  # fmt: skip
    """march with scene contraction: config.march_steps uniform steps of s over [0, 1]
    (contraction.spacing_to_t: linear in t over [near, far], then linear in disparity
    to background_far), each step's point contracted into the grid's [-2, 2]^3. Every
    ray crosses the whole of s, so each keeps the steps in occupied cells."""
    resolution = round(occupied.size ** (1 / 3))
    batch = rays.origins.shape[0]
    step_s = jnp.full((batch,), 1.0 / config.march_steps, jnp.float32)
    t_start = jnp.zeros((batch,), jnp.float32)
    offset = jnp.full((batch,), 0.5, jnp.float32) if jitter is None else jitter
    s_vals = sampling.march_distances(t_start, step_s, num_steps, offset)
    t_vals = contraction.spacing_to_t(jnp.minimum(s_vals, 1.0), config)
    points = rays.origins[:, None, :] + t_vals[..., None] * rays.directions[:, None, :]
    contracted = contraction.contract(points, config.contraction_radius)
    cell = grid_lib.cell_of(tuple(contracted[..., axis] for axis in range(3)), config.grid_bounds,
                            resolution)  # fmt: skip
    inside = s_vals < 1.0
    keep = inside & occupied.reshape(-1)[cell]
    norms = jnp.linalg.norm(rays.directions, axis=-1)
    return Marched(t_start, step_s, offset, keep, step_length, (config, norms))


def packed_distances(
    marched: Marched, ray_index: jnp.ndarray, step_index: jnp.ndarray
) -> jnp.ndarray:
    """[S] float32: the distances of packed steps (ray_index [S] may hold batch for
    unused slots: clipped)."""
    rows = jnp.minimum(ray_index, marched.t_start.shape[0] - 1)
    steps = step_index.astype(jnp.float32) + marched.offset[rows]
    position = marched.t_start[rows] + steps * marched.step_t[rows]
    if marched.warp is None:
        return position
    return contraction.spacing_to_t(jnp.minimum(position, 1.0), marched.warp[0])


def step_lengths(
    marched: Marched, ray_index: jnp.ndarray, step_index: jnp.ndarray
) -> jnp.ndarray | float:
    """The world length of packed steps: marched.step_length for uniform steps; with
    scene contraction [S] float32, the world length of the span of s each covers,
    |d| (t(s + ds/2) - t(s - ds/2)) within [0, 1]."""
    if marched.warp is None:
        return marched.step_length
    config, norms = marched.warp
    rows = jnp.minimum(ray_index, marched.t_start.shape[0] - 1)
    middle = (step_index.astype(jnp.float32) + marched.offset[rows]) * marched.step_t[rows]
    half = 0.5 * marched.step_t[rows]
    lo = contraction.spacing_to_t(jnp.clip(middle - half, 0.0, 1.0), config)
    hi = contraction.spacing_to_t(jnp.clip(middle + half, 0.0, 1.0), config)
    return norms[rows] * (hi - lo)


def evaluate_in_pieces(
    field: Field, ray_index: jnp.ndarray, t: jnp.ndarray, valid: jnp.ndarray, piece: int
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """field on packed samples, `piece` slots at a time, skipping the pieces past the
    last used slot: (rgb [budget, 3], raw density [budget]), zeros in skipped pieces.

    ray_index, t, valid: [budget], a pack whose used slots come first
    (sampling.pack_samples). A budget that is seldom full (late in training, and the
    last rounds of a render, whose few open rays fill a fraction of it) then costs
    the pieces it fills, forward and backward, with one compiled network of `piece`
    rows (a lax.cond per piece in a scan: differentiable). piece <= 0 or >= budget:
    one call of field on the whole budget.
    """
    budget = t.shape[0]
    if piece <= 0 or piece >= budget:
        return field(ray_index, t)
    num_pieces = -(-budget // piece)
    padding = num_pieces * piece - budget
    used = jnp.sum(valid, dtype=jnp.int32)
    ray_pieces = jnp.pad(ray_index, (0, padding), mode="edge").reshape(num_pieces, piece)
    t_pieces = jnp.pad(t, (0, padding)).reshape(num_pieces, piece)
    outputs = jax.eval_shape(field, ray_pieces[0], t_pieces[0])

    def evaluate(carry, inputs):
        first, piece_rays, piece_t = inputs
        values = jax.lax.cond(
            first < used,
            lambda: field(piece_rays, piece_t),
            lambda: jax.tree.map(lambda o: jnp.zeros(o.shape, o.dtype), outputs),
        )
        return carry, values

    firsts = jnp.arange(num_pieces, dtype=jnp.int32) * piece
    _, (rgb, raw) = jax.lax.scan(evaluate, None, (firsts, ray_pieces, t_pieces))
    return rgb.reshape(-1, rgb.shape[-1])[:budget], raw.reshape(-1)[:budget]


class MarchedRender(NamedTuple):
    """What a batch of marched rays renders to.

    rgb: [batch, 3], depth: [batch], disparity: [batch], acc: [batch] float32 (as
      rendering.RenderResult; depth is far for rays that gather no opacity).
    fits: [batch] bool, whether every kept step of the ray was evaluated (training:
      rays that do not fit are left out of the loss; rendering: always True).
    num_samples: [batch] int32, network evaluations spent on each ray.
    num_kept: [batch] int32, march steps of each ray in occupied cells.
    """

    rgb: jnp.ndarray
    depth: jnp.ndarray
    disparity: jnp.ndarray
    acc: jnp.ndarray
    fits: jnp.ndarray
    num_samples: jnp.ndarray
    num_kept: jnp.ndarray


def _finish(
    rgb_sum, acc, depth_sum, fits, num_samples, keep, config: Config, background=None
) -> MarchedRender:
    if background is not None:
        rgb = rgb_sum + (1.0 - acc[..., None]) * background
    else:
        rgb = rgb_sum + (1.0 - acc[..., None]) if config.white_background else rgb_sum
    opaque = acc > 1e-10
    depth = jnp.where(opaque, depth_sum / jnp.where(opaque, acc, 1.0), config.far)
    disparity = 1.0 / jnp.maximum(depth, 1e-10)
    num_kept = jnp.sum(keep, axis=-1, dtype=jnp.int32)
    return MarchedRender(rgb, depth, disparity, acc, fits, num_samples, num_kept)


def cull_hidden_steps(
    density_field: DensityField, marched: Marched, budget: int
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Drops the kept steps that lie behind nearly opaque matter.

    The density network (without gradient) is evaluated at the kept steps packed into
    `budget` slots; a step is dropped when the transmittance in front of it is below
    EARLY_STOP_TRANSMITTANCE, so it could add at most that much to its ray's colour.

    Returns: keep [batch, num_steps] bool (the surviving steps; none for rays that
      did not fit), and fits [batch] bool (the rays that fit the budget).
    """
    batch, num_steps = marched.keep.shape
    pack = sampling.pack_samples(marched.keep, budget)
    t = packed_distances(marched, pack.ray_index, pack.step_index)
    raw = jax.lax.stop_gradient(density_field(pack.ray_index, t))
    density = volume_rendering.density_from_raw(raw)
    lengths = step_lengths(marched, pack.ray_index, pack.step_index)
    optical = jnp.where(pack.valid, density * lengths, 0.0)
    before = volume_rendering.segmented_cumsum(optical, pack.ray_index) - optical
    alive = pack.valid & (before < _STOP_OPTICAL_DEPTH)
    # Slots of unused or hidden steps point past the end and are dropped.
    flat = jnp.where(alive, pack.ray_index * num_steps + pack.step_index, batch * num_steps)
    keep = jnp.zeros((batch * num_steps,), bool).at[flat].set(True, mode="drop")
    return keep.reshape(batch, num_steps), pack.ray_fits


class MarchDraws(NamedTuple):
    """The randomness of one training pass over rays [batch] (each None: none drawn).

    jitter: [batch] uniform offsets of the march's first step (None: no jitter).
    density_noise: [batch * samples_per_ray] noise on the raw density per slot.
    background: [batch, 3] colour behind each ray (None: config.white_background).
    phase: [batch] uniform draws for the thinning (None: the middle of each stride).
    """

    jitter: jnp.ndarray | None = None
    density_noise: jnp.ndarray | None = None
    background: jnp.ndarray | None = None
    phase: jnp.ndarray | None = None


def train_pass(
    field: Field,
    rays: Rays,
    occupied: jnp.ndarray,
    config: Config,
    draws: MarchDraws,
    density_field: DensityField | None = None,
) -> MarchedRender:
    """The training forward pass of the occupancy sampler over rays [batch], with the
    draws of its randomness.

    The kept steps go into batch * samples_per_ray slots (config.compaction:
    'packed', one budget for the batch; 'per_ray', samples_per_ray slots per ray).
    With config.max_samples_per_ray, a ray with more kept steps than that is thinned
    to every s-th of them first (sampling.thin_kept_steps), each then s steps long.
    density_field: the network's density alone, for the culling pass of
      config.cull_samples_per_ray.
    With packed compaction the network sees the budget config.train_piece_samples at a
    time, up to its last used slot (evaluate_in_pieces).
    """
    batch = rays.origins.shape[0]
    marched = march(rays, occupied, config, draws.jitter)
    kept = marched.keep  # In occupied cells, before any culling.
    culled_fits = jnp.ones((batch,), bool)
    if config.cull_samples_per_ray > 0:
        if density_field is None:
            raise ValueError("cull_samples_per_ray > 0 needs the density_field.")
        keep, culled_fits = cull_hidden_steps(
            density_field, marched, batch * config.cull_samples_per_ray
        )
        marched = marched._replace(keep=keep)
    stride = None
    if config.max_samples_per_ray > 0:
        keep, stride = sampling.thin_kept_steps(
            marched.keep, config.max_samples_per_ray, draws.phase
        )
        marched = marched._replace(keep=keep)
    if config.compaction == "packed":
        pack = sampling.pack_samples(marched.keep, batch * config.samples_per_ray)
    else:
        pack = sampling.first_samples_per_ray(marched.keep, config.samples_per_ray)
    t = packed_distances(marched, pack.ray_index, pack.step_index)
    if config.compaction == "packed":
        rgb, raw_density = evaluate_in_pieces(
            field, pack.ray_index, t, pack.valid, config.train_piece_samples
        )
    else:  # Slots per ray: the used ones are not first.
        rgb, raw_density = field(pack.ray_index, t)
    density = volume_rendering.density_from_raw(raw_density, draws.density_noise)
    step_length = step_lengths(marched, pack.ray_index, pack.step_index)
    if stride is not None:
        step_length = step_length * stride[jnp.minimum(pack.ray_index, batch - 1)]
    composite = volume_rendering.composite_packed(
        rgb, density, t, step_length, pack.ray_index, pack.valid, batch
    )
    num_samples = jax.ops.segment_sum(
        pack.valid.astype(jnp.int32), pack.ray_index, batch + 1, indices_are_sorted=True
    )[:batch]
    return _finish(
        composite.rgb,
        composite.acc,
        composite.depth_sum,
        pack.ray_fits & culled_fits,
        num_samples,
        kept,
        config,
        draws.background,
    )


def _render_march(
    rays: Rays, occupied: jnp.ndarray, config: Config, num_steps: int
) -> tuple[Marched, jnp.ndarray]:
    """The deterministic march of a render, thinned to config.render_max_samples_per_ray
    kept steps per ray when set, and each ray's stride [batch] (1, or s: each kept
    step then stands for s steps)."""
    marched = march(rays, occupied, config, None, num_steps)
    strides = jnp.ones((rays.origins.shape[0],), jnp.float32)
    if config.render_max_samples_per_ray > 0:
        thinned, stride = sampling.thin_kept_steps(
            marched.keep, config.render_max_samples_per_ray, None
        )
        marched = marched._replace(keep=thinned)
        strides = strides * stride
    return marched, strides


def render_rounds(
    field: Field,
    rays: Rays,
    occupied: jnp.ndarray,
    config: Config,
    window: int = RENDER_WINDOW,
    round_samples: int = RENDER_ROUND_SAMPLES,
    piece_samples: int = RENDER_PIECE_SAMPLES,
) -> MarchedRender:
    """Deterministic rendering of rays [batch], in rounds with early ray termination.

    The march is cut into blocks of `window` consecutive steps. Each round takes the
    next block holding a kept step of every open ray (one with such blocks left and
    a transmittance still above EARLY_STOP_TRANSMITTANCE), packs the kept steps of
    whole blocks into round_samples slots (rays that do not fit wait for a later
    round), evaluates them piece_samples at a time up to the last used slot
    (evaluate_in_pieces) and composites them behind what the ray has gathered so
    far. The loop ends when no ray is open; each round advances at least the first
    open ray, so it ends. Only the blocks are ranked, not every march step: empty
    blocks cost one test each. With config.render_max_samples_per_ray, a ray with more
    kept steps than that keeps every s-th of them (the middle of each stride), each s
    steps long: the quadrature of a training pass thinned the same way.
    """
    batch = rays.origins.shape[0]
    num_blocks = -(-num_march_steps(config) // window)
    marched, strides = _render_march(rays, occupied, config, num_blocks * window)
    keep = marched.keep.reshape(batch, num_blocks, window)
    occupied_blocks = jnp.any(keep, axis=-1)
    # Per ray, its blocks with kept steps first (in march order): [batch, num_blocks].
    table = sampling.first_samples_per_ray(occupied_blocks, num_blocks).step_index
    table = table.reshape(batch, num_blocks)
    counts = jnp.sum(occupied_blocks, axis=-1, dtype=jnp.int32)
    budget = max(window, min(batch * window, round_samples))
    rows = jnp.arange(batch)

    def is_open(position, optical_depth):
        return (position < counts) & (optical_depth < _STOP_OPTICAL_DEPTH)

    def cond(carry):
        position, optical_depth = carry[0], carry[1]
        return jnp.any(is_open(position, optical_depth))

    def body(carry):
        position, optical_depth, rgb_sum, acc, depth_sum, num_samples = carry
        open_rays = is_open(position, optical_depth)
        block = table[rows, jnp.minimum(position, num_blocks - 1)]
        in_window = open_rays[:, None] & keep[rows, block]
        pack = sampling.pack_samples(in_window, budget)
        packed_rows = jnp.minimum(pack.ray_index, batch - 1)
        steps = block[packed_rows] * window + pack.step_index
        t = packed_distances(marched, pack.ray_index, steps)
        rgb, raw_density = evaluate_in_pieces(field, pack.ray_index, t, pack.valid, piece_samples)
        composite = volume_rendering.composite_packed(
            rgb,
            volume_rendering.density_from_raw(raw_density),
            t,
            step_lengths(marched, pack.ray_index, steps) * strides[packed_rows],
            pack.ray_index,
            pack.valid,
            batch,
            start_optical_depth=optical_depth,
        )
        taken = open_rays & pack.ray_fits
        return (
            position + taken,
            composite.optical_depth,
            rgb_sum + composite.rgb,
            acc + composite.acc,
            depth_sum + composite.depth_sum,
            num_samples + jnp.where(taken, jnp.sum(in_window, axis=-1, dtype=jnp.int32), 0),
        )

    zeros = jnp.zeros((batch,), jnp.float32)
    start = (jnp.zeros((batch,), jnp.int32), zeros, jnp.zeros((batch, 3)), zeros, zeros,
             jnp.zeros((batch,), jnp.int32))  # fmt: skip
    _, _, rgb_sum, acc, depth_sum, num_samples = jax.lax.while_loop(cond, body, start)
    fits = jnp.ones((batch,), bool)
    return _finish(rgb_sum, acc, depth_sum, fits, num_samples, marched.keep, config)
