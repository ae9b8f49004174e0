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
    """

    name: str
    composites_random_background: bool
    contracts_space: bool
