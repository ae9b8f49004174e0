"""What the viewer may change of a sampler at render time, and how a free camera
renders with it. Keyed by the sampler's kind (nerf/samplers/*_options.py): the samplers
know nothing of the viewer.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from jaxnerf.config import Config
from jaxnerf.nerf.samplers import hierarchical_options, occupancy_options, proposal_options
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind

# Field -> (its label, the values offered, the trained one among them).
RenderTimeFields = dict[str, tuple[str, list[int]]]
# A free camera's far bound for the occupancy sampler, whose steps the grid's box bounds.
VIEW_FAR = 1e4


@dataclasses.dataclass(frozen=True)
class SamplerControls:
    """render_time_fields: config -> the fields a viewer may change without retraining.
    view_config: config -> the config a free camera renders with (e.g. bounds for
      cameras far away)."""

    render_time_fields: Callable[[Config], RenderTimeFields]
    view_config: Callable[[Config], Config] = lambda config: config


def _hierarchical_fields(config: Config) -> RenderTimeFields:
    coarse = sorted({config.num_coarse_samples, 16, 32, 64, 128})
    choices = {"num_coarse_samples": ("Coarse samples", coarse)}
    if config.num_fine_samples > 0:  # 0 shows the coarse network alone.
        fine = sorted({config.num_fine_samples, 0, 32, 64, 128, 256})
        choices["num_fine_samples"] = ("Fine samples", fine)
    return choices


def _occupancy_fields(config: Config) -> RenderTimeFields:
    steps = sorted({config.march_steps, 128, 256, 512, 1024})
    return {"march_steps": ("March steps", steps)}


def _occupancy_view(config: Config) -> Config:
    """Outside NDC its steps are bounded by the grid's box (as nerfstudio's box collider
    bounds rays), so a camera farther away than --far, or nearer than --near, still sees
    the whole scene. With scene contraction its steps already reach --background_far."""
    if config.use_ndc or config.scene_contraction:
        return config
    return dataclasses.replace(config, near=0.0, far=VIEW_FAR)


CONTROLS: dict[SamplerKind, SamplerControls] = {
    hierarchical_options.KIND: SamplerControls(_hierarchical_fields),
    occupancy_options.KIND: SamplerControls(_occupancy_fields, _occupancy_view),
    proposal_options.KIND: SamplerControls(lambda config: {}),
}


def controls_for(config: Config) -> SamplerControls:
    return CONTROLS[config.sampler_kind]
