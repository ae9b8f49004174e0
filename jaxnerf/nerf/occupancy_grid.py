"""The occupancy grid: which cells of an axis-aligned box may hold matter.

The grid is an array [R, R, R] of float32 densities over the box, cell (i, j, k) covering
lo + ([i, i + 1], [j, j + 1], [k, k + 1]) * (hi - lo) / R. A cell holds -1 until the
density network first visits it, then a running maximum with decay of the densities
seen there (update_grid). It is thresholded into occupancy (occupied_cells) by the
opacity of one march step, so the same grid serves any step size.

Everything here is pure jax: the grid is part of the train state, updated inside the
jitted train step, and replicated over the devices like the parameters.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import flax
import jax
import jax.numpy as jnp
import numpy as np

Box = tuple[tuple[float, float, float], tuple[float, float, float]]

# The density stored for a cell never visited; such cells count as occupied.
UNVISITED = -1.0


@flax.struct.dataclass
class OccupancyGrid:
    """The grid of a run, part of its train state (and checkpoints).

    density: [R, R, R] float32, per cell the decayed maximum of the densities seen
      there (UNVISITED before the first visit).
    occupied: [R, R, R] bool, the thresholded density as of the last update (all True
      during the warm-up); what the marcher reads.
    """

    density: jnp.ndarray
    occupied: jnp.ndarray


def init_grid(resolution: int) -> OccupancyGrid:
    """A grid whose cells are all unvisited, and so all occupied."""
    shape = (resolution,) * 3
    return OccupancyGrid(
        density=jnp.full(shape, UNVISITED, jnp.float32), occupied=jnp.ones(shape, bool)
    )


def diagonal(box: Box) -> float:
    """Length of the box's diagonal (world units)."""
    lo, hi = box
    return math.sqrt(sum((b - a) ** 2 for a, b in zip(lo, hi, strict=True)))


def march_step(box: Box, march_steps: int) -> float:
    """World distance between consecutive march samples: the diagonal / march_steps."""
    return diagonal(box) / march_steps


def cell_of(
    coordinates: tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray], box: Box, resolution: int
) -> jnp.ndarray:
    """The flat cell index (i * R^2 + j * R + k) of each point.

    coordinates: the points' x, y and z, three float32 arrays [...] of one shape (not
      one array [..., 3]: with 3 innermost, the millions of points of a march vectorise
      poorly, 2x the time).
    Returns: index [...] int32 in [0, R^3); points outside the box get the nearest
      cell's (the march keeps only steps inside it).
    """
    lo, hi = np.asarray(box[0], np.float32), np.asarray(box[1], np.float32)
    index = jnp.zeros(coordinates[0].shape, jnp.int32)
    for axis, coordinate in enumerate(coordinates):
        unit = (coordinate - lo[axis]) / (hi[axis] - lo[axis])
        ijk = jnp.clip(jnp.floor(unit * resolution).astype(jnp.int32), 0, resolution - 1)
        index = index * resolution + ijk
    return index


def occupied_cells(grid: jnp.ndarray, step_size: float, threshold: float) -> jnp.ndarray:
    """Thresholds the grid into occupancy.

    A visited cell is occupied when the opacity of one march step through it,
    1 - exp(-sigma step_size), exceeds min(threshold, the mean of that opacity over the
    visited cells): a grid whose densities are all small keeps its densest cells.
    Unvisited cells are occupied (the warm-up keeps init_grid's all-occupied grid).

    grid: [R, R, R] float32 (init_grid / update_grid).
    Returns: [R^3] bool, flat in the order of cell_of.
    """
    flat = grid.reshape(-1)
    visited = flat >= 0.0
    opacity = 1.0 - jnp.exp(-jnp.maximum(flat, 0.0) * step_size)
    count = jnp.maximum(jnp.sum(visited), 1)
    mean = jnp.sum(jnp.where(visited, opacity, 0.0)) / count
    cut = jnp.minimum(threshold, mean)
    return ~visited | (opacity > cut)


def _scrambled(order: jnp.ndarray, num_cells: int) -> jnp.ndarray:
    """Positions of the fixed scrambled cell order -> cells: [M] int32 -> [M] int32."""
    if num_cells & (num_cells - 1) == 0:
        # Odd multipliers permute Z / 2^n; uint32 products wrap modulo 2^32, a multiple of N.
        scrambled = order.astype(jnp.uint32) * jnp.uint32(0x9E3779B1)
        order = (scrambled % jnp.uint32(num_cells)).astype(jnp.int32)
    return order


def visit_order(update_index: jnp.ndarray, cells_per_update: int, num_cells: int) -> jnp.ndarray:
    """The cells visited by update number update_index: [cells_per_update] int32.

    Update u visits the cells u M, u M + 1, ... (mod the cell count N) of a fixed
    scrambled order (multiplication by an odd constant modulo N when N is a power of
    two, otherwise the plain order), so every cell is visited once in ceil(N / M)
    consecutive updates, in spread-out places.
    """
    cycle = -(-num_cells // cells_per_update)
    start = (update_index % cycle) * cells_per_update
    order = (start + jnp.arange(cells_per_update, dtype=jnp.int32)) % num_cells
    return _scrambled(order, num_cells)


def occupied_visits(candidates: jnp.ndarray, count: int, key: jax.Array) -> jnp.ndarray:
    """Up to `count` distinct cells among the candidates, from a random place.

    The scrambled cell order of visit_order is walked from a uniformly drawn position
    and the first `count` candidate cells met are taken, so over updates every
    candidate is picked about equally often, in spread-out places.

    candidates: [N] bool (e.g. the occupied cells), flat in the order of cell_of.
    Returns: [count] int32 cell indices; N in the slots left over when fewer than
      `count` cells are candidates.
    """
    num_cells = candidates.size
    start = jax.random.randint(key, (), 0, num_cells, dtype=jnp.int32)
    walk = _scrambled((start + jnp.arange(num_cells, dtype=jnp.int32)) % num_cells, num_cells)
    (index,) = jnp.nonzero(candidates[walk], size=count, fill_value=num_cells)
    return jnp.where(index < num_cells, walk[jnp.minimum(index, num_cells - 1)], num_cells)


def cell_points(
    cells: jnp.ndarray, jitter: jnp.ndarray, box: Box, resolution: int
) -> jnp.ndarray:
    """Points inside cells: [M] flat cell indices, [M, 3] offsets in [0, 1) -> [M, 3]."""
    lo, hi = jnp.asarray(box[0], jnp.float32), jnp.asarray(box[1], jnp.float32)
    i, j, k = cells // resolution**2, (cells // resolution) % resolution, cells % resolution
    ijk = jnp.stack([i, j, k], axis=-1).astype(jnp.float32)
    return lo + (ijk + jitter) / resolution * (hi - lo)


class GridUpdate(NamedTuple):
    """What every update of a grid does (static, hashable): the box the grid covers, the
    decay of a visited cell's old density, the cells of the sweep one update visits,
    and how many occupied cells outside the sweep it visits besides."""

    box: Box
    decay: float
    cells_per_update: int
    occupied_per_update: int = 0


def update_grid(
    grid: jnp.ndarray,
    density_fn: Callable[[jnp.ndarray], jnp.ndarray],
    key: jax.Array,
    update_index: jnp.ndarray,
    update: GridUpdate,
    occupied: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """One grid update: the density network visits update.cells_per_update cells of the
    scrambled order (visit_order), and up to update.occupied_per_update other cells
    among the occupied ones (occupied_visits), so that occupied cells are refreshed,
    and pruned once empty, more often than the sweep of every cell comes round.

    Each visited cell is queried at one uniformly jittered point inside it and keeps
    max(decay * old, new) (the new density alone on its first visit).

    grid: [R, R, R] float32.
    density_fn: [M, 3] points -> [M] float32 densities (sigma >= 0), pure.
    key: the randomness of this update (the jitter, and where the walk over the
      occupied cells starts).
    update_index: scalar int32, which block of visit_order to visit.
    occupied: [R, R, R] bool, the occupancy the visits of occupied cells pick from
      (needed when update.occupied_per_update > 0).
    Returns: the updated [R, R, R] grid.
    """
    box, decay, cells_per_update, occupied_per_update = update
    resolution = grid.shape[0]
    num_cells = grid.size
    cells = visit_order(update_index, min(cells_per_update, num_cells), num_cells)
    if occupied_per_update > 0:
        if occupied is None:
            raise ValueError("occupied_per_update > 0 needs the occupancy to pick from.")
        # Cells of this update's sweep are left out, so that no cell is visited twice.
        candidates = occupied.reshape(-1).at[cells].set(False, unique_indices=True)
        extra = occupied_visits(candidates, occupied_per_update, jax.random.fold_in(key, 1))
        cells = jnp.concatenate([cells, extra])
    jitter = jax.random.uniform(key, (cells.shape[0], 3))
    density = density_fn(cell_points(cells, jitter, box, resolution))
    flat = grid.reshape(-1)
    old = flat[jnp.minimum(cells, num_cells - 1)]
    new = jnp.where(old < 0.0, density, jnp.maximum(decay * old, density))
    # Slots past the last cell (no occupied cell left to pick) are dropped.
    flat = flat.at[cells].set(new, mode="drop", unique_indices=occupied_per_update == 0)
    return flat.reshape(grid.shape)


def ray_box_interval(
    origins: jnp.ndarray, directions: jnp.ndarray, box: Box
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Where each ray is inside the box (slab method).

    origins, directions: [batch, 3] float32 (directions need not be unit length).
    Returns: t_enter, t_exit [batch] float32; t_enter >= t_exit when the ray misses.
    """
    lo, hi = jnp.asarray(box[0], jnp.float32), jnp.asarray(box[1], jnp.float32)
    # A zero direction component gives +-inf slabs (or nan at the boundary: treated as
    # a miss below), which is right for a ray parallel to those faces.
    safe = jnp.where(directions == 0.0, 1e-12, directions)
    t_lo, t_hi = (lo - origins) / safe, (hi - origins) / safe
    t_enter = jnp.max(jnp.minimum(t_lo, t_hi), axis=-1)
    t_exit = jnp.min(jnp.maximum(t_lo, t_hi), axis=-1)
    return t_enter, t_exit


def box_text(box: Box) -> str:
    """The box as people read it in messages: '[x0, y0, z0] to [x1, y1, z1]'."""
    return " to ".join(f"[{', '.join(f'{v:g}' for v in corner)}]" for corner in box)


def fraction_leaving_box(origins, directions, near: float, far: float, box: Box) -> float:
    """The fraction of rays whose segment from near to far does not stay in the box.

    origins, directions: [num_rays, 3] (numpy); the box is convex, so a segment stays
    inside when both of its ends do.
    """
    origins, directions = np.asarray(origins), np.asarray(directions)
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    inside = np.ones(len(origins), bool)
    for t in (near, far):
        ends = origins + t * directions
        inside &= np.all((ends >= lo - 1e-6) & (ends <= hi + 1e-6), axis=-1)
    return float(1.0 - np.mean(inside)) if len(origins) else 0.0


def ndc_box_warnings(box: Box, origins, directions, near: float, far: float) -> list[str]:
    """What looks wrong about a grid box for NDC rays: some that leave it.

    In NDC every ray should stay inside the box from near to far; the parts outside get
    no sample, so those pixels render as background.
    origins, directions: [num_rays, 3] NDC rays (numpy), e.g. a subsample of the
    training rays.
    """
    leaving = fraction_leaving_box(origins, directions, near, far, box)
    if leaving <= 0.001:
        return []
    return [
        f"{leaving:.1%} of the training rays leave the occupancy grid's box {box_text(box)} "
        "(--grid_box, NDC coordinates) between near and far: their pixels get no "
        "samples there. Widen the box's x and y range, e.g. "
        "--grid_box=-2,-2,-1,2,2,1."
    ]


def box_warnings(box: Box, camera_to_worlds) -> list[str]:
    """What looks wrong about a grid box for a set of (non-NDC) cameras.

    A camera inside the box sees the grid around it (the box should hold the scene,
    not the cameras); a box that no camera's look direction crosses is probably
    elsewhere than the scene.
    camera_to_worlds: [N, 4, 4] or [N, 3, 4] poses (OpenGL convention: look = -z).
    Returns: warning sentences (empty when the box looks right).
    """
    poses = np.asarray(camera_to_worlds, np.float64)
    centres, looks = poses[:, :3, 3], -poses[:, :3, 2]
    lo, hi = np.asarray(box[0]), np.asarray(box[1])
    warnings = []
    inside = np.all((centres > lo) & (centres < hi), axis=-1)
    if inside.any():
        warnings.append(
            f"{int(inside.sum())} of {len(poses)} cameras are inside the occupancy grid's box "
            f"{box_text(box)} (--grid_box): it should hold the scene, not the cameras."
        )
    t_enter, t_exit = ray_box_interval(
        jnp.asarray(centres, jnp.float32), jnp.asarray(looks, jnp.float32), box
    )
    hits = np.asarray(t_exit) > np.maximum(np.asarray(t_enter), 0.0)
    if not hits.any():
        warnings.append(
            f"no camera looks at the occupancy grid's box {box_text(box)} (--grid_box): the scene "
            "is probably elsewhere; --grid_box takes 'x0,y0,z0,x1,y1,z1'."
        )
    return warnings
