"""The one config object: a frozen dataclass composed of each layer's options, built
from absl flags (config_flags.py), saved as JSON.

Each layer declares the fields it reads beside its code, with their help texts and
rules (jaxnerf/option_rules.py): the scene's (scenes/scene_options.py), the samplers'
(nerf/samplers/*_options.py), the networks' (nerf/network_options.py), the
optimisation's (training/optimisation_options.py), the run's (runs/run_options.py), the
viewer's and the hosts'. Config is all of them in one flat object: one flag per field,
so every flag, flagfile and saved config.json reads as before; the flags, the saved
config.json and the object passed into jitted code can never drift apart. The dataclass
is hashable, so it can be a static argument of `jax.jit`. A part's checks run on the
whole Config, so they may read another part's fields (--lindisp needs --near).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

from jaxnerf.errors import ConfigError
from jaxnerf.hosts.host_options import HostOptions
from jaxnerf.nerf.network_options import NetworkOptions
from jaxnerf.nerf.samplers.hierarchical_options import HierarchicalOptions
from jaxnerf.nerf.samplers.occupancy_options import OccupancyOptions
from jaxnerf.nerf.samplers.proposal_options import ProposalOptions
from jaxnerf.nerf.samplers.sampler_options import KINDS, SamplerOptions
from jaxnerf.runs.run_options import RunOptions
from jaxnerf.scenes.scene_options import SceneOptions
from jaxnerf.training.optimisation_options import OptimisationOptions
from jaxnerf.viewer.viewer_options import ViewerOptions


@dataclasses.dataclass(frozen=True)
class Config(
    # A dataclass takes its bases' fields from the last base to the first: these are in
    # the fields' order backwards, the scene's fields first (the order of config_fields,
    # of run.flags and of the names in a resume's "other values" message).
    HostOptions,
    ViewerOptions,
    RunOptions,
    OptimisationOptions,
    NetworkOptions,
    OccupancyOptions,
    ProposalOptions,
    HierarchicalOptions,
    SamplerOptions,
    SceneOptions,
):
    """All options of a run, each layer's in one flat object. Defaults are the paper's
    Blender setup."""

    def validate(self) -> Config:
        """Raises ConfigError naming the flag when a value is out of range or the
        values disagree: each field's least value, then each part's checks."""
        for field in dataclasses.fields(self):
            least, value = field.metadata.get("minimum"), getattr(self, field.name)
            if least is not None and value < least:
                what = "a positive integer" if least == 1 else f">= {least}"
                raise ConfigError(f"--{field.name} must be {what}, got {value}.")
        self.check_scene()
        self.check_hierarchical()
        self.check_network()
        self.check_optimisation()
        self.check_sampler()
        self.check_proposal()
        self.check_occupancy()
        self.check_hosts()
        self.check_run()
        return self

    def for_compile(self) -> Config:
        """This config with the run-management fields at their defaults.

        Jitted functions take the config as a static argument; this keeps a change of
        folder or print interval from triggering a recompile.
        """
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in _NOT_COMPILED}
        return dataclasses.replace(self, **defaults)

    def for_rendering(self) -> Config:
        """for_compile() with the fields only the train step reads at their defaults:
        the static config of rendering (and, seed put back, of initialisation)."""
        defaults = {
            f.name: f.default for f in dataclasses.fields(self) if f.name in _TRAIN_STEP_ONLY
        }
        return dataclasses.replace(self.for_compile(), **defaults)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    def save(self, path: str | os.PathLike) -> None:
        """Writes the config as JSON atomically (temp file, then rename)."""
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            f.write(self.to_json() + "\n")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Config:
        try:
            with open(path) as f:
                values = json.load(f)
        except FileNotFoundError:
            raise ConfigError(f"No config at {path}: is this a jaxnerf train_dir?") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not valid JSON ({e}); restore or delete it.") from None
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{path} has unknown fields {unknown}: written by another version?")
        # What a saved run is asked first (its sampler's kind), so checked on reading.
        sampler = values.get("sampler", "hierarchical")
        if sampler not in KINDS:
            raise ConfigError(
                f"{path} names --sampler={sampler!r}, none of {', '.join(KINDS)}: written by "
                "another version?"
            )
        return cls(**values)


def _fields_where(rule: str, value: Any) -> frozenset[str]:
    """The names of the Config fields whose option rule (option_rules.option) has this value."""
    return frozenset(f.name for f in dataclasses.fields(Config) if f.metadata[rule] == value)


# The field sets of the option rules. SAFE_TO_CHANGE_ON_RESUME: what a resumed run may change
# with --allow_config_change (others are refused). NOT_COMPARED_ON_RESUME: what resuming
# does not compare. _NOT_COMPILED: what for_compile() resets. _TRAIN_STEP_ONLY: what
# for_rendering() resets besides.
SAFE_TO_CHANGE_ON_RESUME = _fields_where("resume", "safe")
NOT_COMPARED_ON_RESUME = _fields_where("compared_on_resume", False)
_NOT_COMPILED = _fields_where("compiled", False)
_TRAIN_STEP_ONLY = _fields_where("train_step_only", True)


def config_fields() -> list[dataclasses.Field]:
    return list(dataclasses.fields(Config))
