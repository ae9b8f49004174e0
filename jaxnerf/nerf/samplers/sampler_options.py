"""Which sampler, and the options every sampler reads: the box of the scene, its
contraction, the background, the noise on densities, the grouping of rays.

A part of the one Config (jaxnerf/config.py composes it). --sampler is checked against
the kinds the samplers' options modules declare, and the flags that need a capability
against the chosen kind.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.nerf.samplers import hierarchical_options, occupancy_options, proposal_options
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind
from jaxnerf.option_rules import option

# --sampler's values, and what each can do (samplers/registry.py maps them to the
# samplers; a layout test keeps the two the same).
KINDS: dict[str, SamplerKind] = {
    module.KIND.name: module.KIND
    for module in (hierarchical_options, occupancy_options, proposal_options)
}


@dataclasses.dataclass(frozen=True)
class SamplerOptions:
    """The fields of Config that choose the sampler or that every sampler reads."""

    sampler: str = option(
        "hierarchical",
        "'hierarchical': the paper's coarse and fine networks on stratified and importance "
        "samples. 'occupancy': one network on uniform steps through an occupancy grid that "
        "skips empty space (the num_*_samples flags are then unused). 'proposal': small "
        "proposal density networks place the samples of one network (mip-NeRF 360's, "
        "nerfacto's), the proposal_* flags.",
    )
    density_noise: float = option(
        0.0, "Std of Gaussian noise on raw density while training.", train_step_only=True
    )
    background_far: float = option(
        0.0,
        "Proposal sampler: the farthest distance sampled. Above --far, the samples cover "
        "[near, far] linearly and (far, background_far] linearly in disparity, each half "
        "of the first proposal's samples (a background far behind the object); 0: only "
        "[near, far].",
    )
    scene_contraction: bool = option(
        False,
        "Contract space beyond --contraction_radius into a ball of radius 2 before the "
        "network sees a point (mip-NeRF 360): a background at any distance fits the hash "
        "encoding (and the occupancy grid), whose box becomes [-2, 2]^3. Needs "
        "--sampler=proposal or --sampler=occupancy (which then marches to --background_far).",
    )
    contraction_radius: float = option(
        2.0, "Scene contraction: the world radius left as it is (mapped to the unit ball)."
    )
    random_background: bool = option(
        False,
        "Occupancy and proposal samplers: composite each training ray's pixel (by its "
        "alpha, 1 where the image has none) and its render on a random colour, so that "
        "empty space must be transparent, not white, and opaque pixels must end opaque.",
    )
    grid_box: str = option(
        "",
        "Occupancy grid box, and the box the hash encoding covers (--encoding=hash, either "
        "sampler): 'x0,y0,z0,x1,y1,z1', or r for [-r, r]^3. Empty: [-1.5, 1.5]^3 "
        "for Blender scenes; with NDC rays (LLFF) [-1.5, 1.5]^2 x [-1, 1], the NDC depth "
        "range and room for the rays of cameras beside the reference one, which leave "
        "the NDC cube's sides; the cube [-1, 1]^3 for spherified LLFF and DeepVoxels "
        "(around the unit ball their near/far rules assume).",
    )
    # Safe on resume: how rays are grouped changes only the order of float sums, not the
    # result (jaxnerf.train refuses it with the occupancy sampler, whose groups share the
    # sample budget).
    group_rays: int = option(
        0,
        "Rays evaluated together within a train step or render chunk; the batch runs group "
        "by group (gradients summed), so activations stay in cache and memory stays "
        "bounded. 0: about 12288 samples per group on a CPU, the whole batch elsewhere.",
        resume="safe",
        minimum=0,
    )

    @property
    def sampler_kind(self) -> SamplerKind:
        """The chosen sampler's kind (check_sampler has checked the name)."""
        return KINDS[self.sampler]

    def check_sampler(self) -> None:
        """Raises ConfigError naming the flag when the sampler cannot do what is asked."""
        if self.sampler not in KINDS:
            names = ", ".join(repr(n) for n in KINDS)
            raise ConfigError(f"--sampler must be one of {names}, got {self.sampler!r}.")
        if self.density_noise < 0:
            raise ConfigError(f"--density_noise must be >= 0, got {self.density_noise}.")
        if self.random_background and not self.sampler_kind.composites_random_background:
            able = [k.name for k in KINDS.values() if k.composites_random_background]
            raise ConfigError(
                f"--random_background needs a sampler that composites on it: {', '.join(able)}."
            )
        if self.scene_contraction and not self.sampler_kind.contracts_space:
            able = [k.name for k in KINDS.values() if k.contracts_space]
            raise ConfigError(
                f"--scene_contraction needs --sampler={' or '.join(able)} "
                "(the hierarchical sampler's samples, linear in depth, cover a bounded box)."
            )
        if self.background_far and self.background_far <= self.far:
            raise ConfigError(
                f"--background_far={self.background_far:g} must exceed --far={self.far:g} "
                "(or be 0: no background beyond --far)."
            )
        if self.contraction_radius <= 0:
            raise ConfigError(
                f"--contraction_radius must be positive, got {self.contraction_radius}."
            )
        _ = self.grid_bounds  # Parses --grid_box, raising ConfigError when malformed.

    @property
    def grid_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The occupancy grid's box as ((x0, y0, z0), (x1, y1, z1)), from --grid_box."""
        text = self.grid_box.strip()
        if not text:
            if self.scene_contraction:  # Everything contracts into the ball of radius 2.
                return (-2.0, -2.0, -2.0), (2.0, 2.0, 2.0)
            if self.use_ndc:
                # Rays of the other cameras cross NDC x, y up to about +-1.45 (fern).
                return (-1.5, -1.5, -1.0), (1.5, 1.5, 1.0)
            # DeepVoxels' near/far rule (camera distance -/+ 1) assumes the unit ball.
            r = 1.5 if self.dataset == "blender" else 1.0
            return (-r, -r, -r), (r, r, r)
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) == 1 and values[0] > 0:
            r = values[0]
            return (-r, -r, -r), (r, r, r)
        if len(values) == 6 and all(a < b for a, b in zip(values[:3], values[3:], strict=True)):
            return tuple(values[:3]), tuple(values[3:])
        raise ConfigError(
            f"--grid_box={self.grid_box!r} must be 'x0,y0,z0,x1,y1,z1' with x0 < x1, y0 < y1 "
            "and z0 < z1, or one positive number r for the cube [-r, r]^3."
        )
