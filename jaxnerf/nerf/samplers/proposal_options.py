"""The proposal sampler's options (proposal.py): its proposal networks, their
samples and losses.

A part of the one Config (jaxnerf/config.py composes it): this sampler's fields, its
kind (what the config checks before the sampler is imported) and its checks.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind
from jaxnerf.option_rules import option

KIND = SamplerKind("proposal", composites_random_background=True, contracts_space=True)


@dataclasses.dataclass(frozen=True)
class ProposalOptions:
    """The proposal sampler's fields of Config."""

    proposal_levels: int = option(
        1, "Proposal sampler: proposal networks, one after the other (1 or 2).", minimum=1
    )
    proposal_samples: int = option(
        64, "Proposal sampler: samples each proposal network is evaluated at.", minimum=1
    )
    final_samples: int = option(
        32, "Proposal sampler: samples the final network is evaluated at.", minimum=1
    )
    interlevel_loss_weight: float = option(
        1.0,
        "Proposal sampler: weight of mip-NeRF 360's interlevel loss, which trains the "
        "proposal networks to bound the final network's weights.",
        train_step_only=True,
    )
    proposal_anneal_steps: int = option(
        0,
        "Proposal sampler: over the first N steps the proposal histograms are raised to a "
        "power rising from 0 (uniform: the final samples spread along the whole ray) to 1 "
        "(nerfacto's annealing, slope 10); 0: off.",
        minimum=0,
        train_step_only=True,
    )
    distortion_loss_weight: float = option(
        0.0,
        "Proposal sampler: weight of mip-NeRF 360's distortion loss on the final weights "
        "(0: none; nerfacto uses 0.002).",
        train_step_only=True,
    )

    def check_proposal(self) -> None:
        if self.proposal_levels > 2:
            raise ConfigError(f"--proposal_levels must be 1 or 2, got {self.proposal_levels}.")
