"""The occupancy sampler's options (occupancy.py, nerf/occupancy_grid.py and
nerf/ray_marching.py): its grid, its march and its sample budget.

A part of the one Config (jaxnerf/config.py composes it): this sampler's fields, its
kind (what the config checks before the sampler is imported) and its checks.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind
from jaxnerf.option_rules import option

# The values of --compaction.
COMPACTIONS = ("packed", "per_ray")
# Each group of rays has its share of the sample budget: grouping decides which rays fit,
# so it changes what is trained.
KIND = SamplerKind("occupancy", composites_random_background=True, contracts_space=True,
                   covers_grid_box=True, grouping_changes_training=True,
                   compactions=COMPACTIONS)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class OccupancyOptions:
    """The occupancy sampler's fields of Config."""

    grid_resolution: int = option(128, "Occupancy grid cells per side of the box.", minimum=1)
    grid_update_every: int = option(
        16,
        "Training steps between occupancy grid updates.",
        train_step_only=True,
        minimum=1,
    )
    grid_update_cells: int = option(
        0,
        "Cells the density network visits per grid update (0: an eighth of the grid).",
        train_step_only=True,
        minimum=0,
    )
    grid_update_occupied_cells: int = option(
        0,
        "Cells among the occupied ones each grid update visits besides those of "
        "--grid_update_cells, so occupied cells are pruned sooner once empty.",
        train_step_only=True,
        minimum=0,
    )
    grid_warmup_steps: int = option(
        256,
        "First steps in which every cell counts as occupied; the grid's first update, "
        "after them, visits every cell.",
        train_step_only=True,
        minimum=0,
    )
    grid_decay: float = option(
        0.95,
        "Each visit keeps max(decay * old density, new density) in a cell.",
        train_step_only=True,
    )
    grid_threshold: float = option(
        0.01,
        "A cell is occupied when the opacity of one march step through it, 1 - exp(-sigma "
        "step), exceeds this (or the grid's mean opacity, if lower).",
    )
    march_steps: int = option(
        512,
        "Occupancy sampler: march steps along the box diagonal (step = diagonal / this).",
        minimum=1,
    )
    samples_per_ray: int = option(
        32,
        "Occupancy sampler: network evaluations per ray of a training batch, on average; "
        "batch_size * this is the step's fixed sample budget, and rays whose samples do not "
        "fit drop out of that step's loss (a dynamic batch with static shapes).",
        train_step_only=True,
        minimum=1,
    )
    cull_samples_per_ray: int = option(
        0,
        "Occupancy sampler, training: first run the density network (no gradient) on up to "
        "this many kept steps per ray of the batch on average, and drop the steps behind "
        "which less than 1e-4 of the light gets through before the training pass "
        "(0: no such pass). Rays whose steps do not fit this budget sit the step out.",
        train_step_only=True,
        minimum=0,
    )
    max_samples_per_ray: int = option(
        0,
        "Occupancy sampler, training: a ray with more kept steps than this keeps every s-th "
        "of them (s = ceil(kept / this), from a random first one), each standing for s "
        "steps, so that rays through a still foggy grid fit the budget at a coarser "
        "quadrature (0: never thinned). Rendering always takes every step.",
        train_step_only=True,
        minimum=0,
    )
    render_max_samples_per_ray: int = option(
        0,
        "Occupancy sampler, rendering: a ray with more kept steps than this keeps every "
        "s-th of them (the middle of each stride), as --max_samples_per_ray thins a "
        "training ray (0: every step). With the grid held all-occupied, the same "
        "evaluations per ray as training, none concentrated on surfaces.",
        minimum=0,
    )
    # Safe on resume: pieces of the network's evaluation are the same samples at other
    # float rounding.
    train_piece_samples: int = option(
        0,
        "Occupancy sampler, training with packed compaction: the network evaluates the "
        "step's budget this many samples at a time and skips the pieces past its last "
        "used slot, forward and backward (0: the whole budget in one call).",
        resume="safe",
        train_step_only=True,
        minimum=0,
    )
    compaction: str = option(
        "packed",
        "Occupancy sampler, training: 'packed' (the kept samples of the batch packed into "
        "one budget, rays with none cost nothing) or 'per_ray' (the first samples_per_ray "
        "kept samples of each ray).",
        train_step_only=True,
    )

    def check_occupancy(self) -> None:
        if self.compaction not in COMPACTIONS:
            raise ConfigError(
                f"--compaction must be 'packed' or 'per_ray', got {self.compaction!r}."
            )
        if not 0 <= self.grid_decay <= 1:
            raise ConfigError(f"--grid_decay must be in [0, 1], got {self.grid_decay}.")
        if not 0 < self.grid_threshold < 1:
            raise ConfigError(f"--grid_threshold must be in (0, 1), got {self.grid_threshold}.")
        if self.grid_resolution > 1024:
            raise ConfigError(
                f"--grid_resolution={self.grid_resolution} is over 1024 (a 2^30-cell grid); "
                "128 or 256 is plenty."
            )
