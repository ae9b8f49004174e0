"""The hierarchical sampler's options (hierarchical.py): the paper's stratified and
importance samples.

A part of the one Config (jaxnerf/config.py composes it): this sampler's fields, its
kind (what the config checks before the sampler is imported) and its checks.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind
from jaxnerf.option_rules import option

KIND = SamplerKind("hierarchical", composites_random_background=False, contracts_space=False)


@dataclasses.dataclass(frozen=True)
class HierarchicalOptions:
    """The hierarchical sampler's fields of Config."""

    num_coarse_samples: int = option(
        64, "Stratified samples per ray for the coarse network.", minimum=1
    )
    num_fine_samples: int = option(
        128,
        "Importance samples per ray for the fine network (0: none).",
        minimum=0,
    )
    lindisp: bool = option(False, "Space the stratified samples linearly in disparity.")

    def check_hierarchical(self) -> None:
        """Raises ConfigError naming the flag when the sample counts cannot work."""
        if self.lindisp and self.near <= 0:
            raise ConfigError("--lindisp needs --near > 0 (disparity 1/near must be finite).")
        if self.num_coarse_samples < 2 and self.num_fine_samples > 0:
            raise ConfigError("Hierarchical sampling needs --num_coarse_samples >= 2.")
        if self.num_fine_samples > 0 and self.num_coarse_samples < 3:
            raise ConfigError("--num_fine_samples > 0 needs --num_coarse_samples >= 3.")
