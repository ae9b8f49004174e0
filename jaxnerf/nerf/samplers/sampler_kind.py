"""What the config must know of a sampler before any sampler's code is imported: its
name and what it can do. Each sampler's options module declares its kind; the sampler
carries it (Sampler.kind), and sampler_options checks --sampler and the flags that need
a capability against the kinds."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class SamplerKind:
    """name: the value of --sampler.
    composites_random_background: it trains on random background colours
      (--random_background).
    contracts_space: it samples contracted space (--scene_contraction).
    covers_grid_box: it covers the grid's box (--grid_box) rather than [near, far], so
      the box is checked against the cameras' rays.
    grouping_changes_training: --group_rays changes what it trains (each group has its
      own sample budget), so a resumed run may not change it.
    compactions: the ways it packs a batch's samples (--compaction), where it has a
      choice.
    """

    name: str
    composites_random_background: bool
    contracts_space: bool
    covers_grid_box: bool = False
    grouping_changes_training: bool = False
    compactions: tuple[str, ...] = ()
