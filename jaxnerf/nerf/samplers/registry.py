"""The one place that maps a sampler's name (--sampler) to its implementation.

Adding a sampler is its module and its options module (with its kind) beside these;
the options module among those sampler_options.KINDS is built from (which --sampler is
checked against) and its options class among Config's bases; the sampler in SAMPLERS
here; its entries in reports/sample_budgets.BUDGETS and viewer/sampler_controls.CONTROLS
(layout tests keep all of them the same)."""

from __future__ import annotations

import jax

from jaxnerf.config import Config
from jaxnerf.nerf.networks import Params
from jaxnerf.nerf.samplers.base import Sampler
from jaxnerf.nerf.samplers.hierarchical import HIERARCHICAL
from jaxnerf.nerf.samplers.occupancy import OCCUPANCY
from jaxnerf.nerf.samplers.proposal import PROPOSAL

SAMPLERS: dict[str, Sampler] = {
    sampler.kind.name: sampler for sampler in (HIERARCHICAL, OCCUPANCY, PROPOSAL)
}


def sampler_named(name: str) -> Sampler:
    """The implementation of --sampler=name (config.validate has checked the name)."""
    return SAMPLERS[name]


def sampler_for(config: Config) -> Sampler:
    """The implementation of config.sampler."""
    return sampler_named(config.sampler)


def init_params(key: jax.Array, config: Config) -> Params:
    """The parameters at step 0 of config's sampler: {"coarse", "fine"} (no "fine"
    without fine samples) for the hierarchical one, {"field"} for the occupancy one."""
    return sampler_for(config).init_params(key, config)
