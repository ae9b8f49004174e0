"""What the sweep's reports know of each sampler: the fields that set how many samples
a ray gets (the findings' sample-budget axis), a run's place and label on that axis, a
config's budget in a table's few characters, and whether the paper's tables hold its
runs. Keyed by the sampler's kind (nerf/samplers/*_options.py): the samplers know
nothing of the reports.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from jaxnerf.nerf.samplers import hierarchical_options, occupancy_options, proposal_options
from jaxnerf.nerf.samplers.sampler_kind import SamplerKind
from jaxnerf.nerf.samplers.sampler_options import KINDS

# A config's values (a dict as in config.json).
Values = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class SampleBudget:
    """fields: the config fields that set how many samples a ray gets.
    point: (values, evaluations per ray its evaluation measured or None) -> (x, label),
      a run's place on a sample-budget axis.
    text: values -> the budget in a few characters, for tables.
    in_the_paper: whether it is the paper's own sampler (whose rows its tables hold).
    """

    fields: frozenset[str]
    point: Callable[[Values, float | None], tuple[float, str]]
    text: Callable[[Values], str]
    in_the_paper: bool = False


def _hierarchical_point(values: Values, measured: float | None) -> tuple[float, str]:
    coarse, fine = values["num_coarse_samples"], values["num_fine_samples"]
    return coarse + fine, f"{coarse} + {fine}"


def _occupancy_point(values: Values, measured: float | None) -> tuple[float, str]:
    # Its evaluations differ from ray to ray: the measured mean where there is one.
    x = measured if measured is not None else float(values["samples_per_ray"])
    return x, f"{values['march_steps']} steps, budget {values['samples_per_ray']}/ray"


def _proposal_point(values: Values, measured: float | None) -> tuple[float, str]:
    levels, samples, final = (values["proposal_levels"], values["proposal_samples"],
                              values["final_samples"])  # fmt: skip
    return levels * samples + final, f"{levels}x{samples} + {final}"


BUDGETS: dict[SamplerKind, SampleBudget] = {
    hierarchical_options.KIND: SampleBudget(
        fields=frozenset({"num_coarse_samples", "num_fine_samples"}),
        point=_hierarchical_point,
        text=lambda v: f"{v['num_coarse_samples']}+{v['num_fine_samples']}",
        in_the_paper=True,
    ),
    occupancy_options.KIND: SampleBudget(
        fields=frozenset({"march_steps", "samples_per_ray", "max_samples_per_ray",
                          "render_max_samples_per_ray", "train_piece_samples"}),  # fmt: skip
        point=_occupancy_point,
        text=lambda v: f"{v['march_steps']} steps, {v['samples_per_ray']}/ray",
    ),
    proposal_options.KIND: SampleBudget(
        fields=frozenset({"proposal_samples", "final_samples", "proposal_levels"}),
        point=_proposal_point,
        text=lambda v: _proposal_point(v, None)[1],
    ),
}


def budget_of(sampler: str) -> SampleBudget:
    """The budget of the sampler --sampler=sampler names (a validated config's)."""
    return BUDGETS[KINDS[sampler]]
