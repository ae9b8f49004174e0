"""Flags and flagfiles into a Config: one absl flag per field, the Config built from
the parsed flags (the --near/--far a dataset's scenes decide filled in), a flagfile
read into typed values, and the built-in scene's demo preset, which ships with the
package (demo.flags beside this module)."""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
from typing import Any

from jaxnerf.config import Config, config_fields
from jaxnerf.errors import ConfigError
from jaxnerf.scenes.scene_options import NDC_BOUNDS, BoundsReaderOf

# The built-in scene's preset: what `python -m jaxnerf.train` runs with no flags (the
# README's first command; its figures: the README's results at a glance).
# experiments/demo.flags is the same file (a test keeps them equal), beside the other
# presets; experiments/demo_hierarchical.flags is the paper's sampler on the same scene.
DEMO_FLAGFILE = pathlib.Path(__file__).with_name("demo.flags")


@functools.cache
def _demo_values() -> tuple[tuple[str, Any], ...]:
    return tuple(read_flagfile(DEMO_FLAGFILE).items())


def demo_preset() -> dict[str, Any]:
    """The demo preset's values (a fresh dict each call)."""
    return dict(_demo_values())


def define_flags() -> None:
    """Defines one absl flag per Config field (call once, in an app's main module)."""
    from absl import flags

    for field in config_fields():
        help_text = field.metadata["help"]
        if field.type in ("bool", bool):
            flags.DEFINE_bool(field.name, field.default, help_text)
        elif field.type in ("int", int):
            flags.DEFINE_integer(field.name, field.default, help_text)
        elif field.type in ("float", float):
            flags.DEFINE_float(field.name, field.default, help_text)
        else:
            flags.DEFINE_string(field.name, field.default, help_text)


def with_default_bounds(
    config: Config, given: set[str], bounds_reader_of: BoundsReaderOf
) -> Config:
    """The config with the --near/--far the user left unset at their dataset's defaults.

    NDC rays take 0 and 1; a dataset whose bounds are data takes the scene's, read from
    config.data_dir; any other keeps the flags' defaults.
    given: names of the fields the user set (on the command line, in a flagfile or preset).
    bounds_reader_of: dataset name -> the function reading its scene's bounds, None where
      they are flags (jaxnerf.scenes.datasets.bounds_reader_of; this module reads no files).
    """
    if config.use_ndc:
        # NDC depths run from 0 (the near plane) to 1 (infinity): the Blender defaults
        # of --near/--far mean nothing there.
        bounds = NDC_BOUNDS
    else:
        read_bounds = bounds_reader_of(config.dataset)
        if read_bounds is None or {"near", "far"} <= given:
            return config
        bounds = read_bounds(config.data_dir)
    return dataclasses.replace(
        config, **{name: value for name, value in bounds.items() if name not in given}
    )


def config_from_flags(
    overrides_for_unset: dict[str, Any] | None = None,
    *,
    bounds_reader_of: BoundsReaderOf,
) -> Config:
    """Builds the Config from parsed absl flags.

    overrides_for_unset: values (e.g. a preset) used for flags the user did not set
      on the command line or in a flagfile.
    bounds_reader_of: dataset name -> the function reading its scene's --near/--far, or
      None (jaxnerf.scenes.datasets.bounds_reader_of); see with_default_bounds.
    """
    from absl import flags

    values, given = {}, set()
    for field in config_fields():
        flag = flags.FLAGS[field.name]
        if overrides_for_unset and field.name in overrides_for_unset and not flag.present:
            values[field.name] = overrides_for_unset[field.name]
            given.add(field.name)
        else:
            values[field.name] = flag.value
            if flag.present:
                given.add(field.name)
    return with_default_bounds(Config(**values), given, bounds_reader_of).validate()


def read_flagfile(path: str | os.PathLike) -> dict[str, Any]:
    """Parses a `--name=value` flagfile into typed Config values (for presets)."""
    types = {f.name: f.type for f in config_fields()}
    values: dict[str, Any] = {}
    with open(path) as f:
        for raw_line in f:
            line = raw_line.strip()
            if not line or line.startswith("#"):
                continue
            name, has_value, value = line.removeprefix("--").partition("=")
            if not has_value and name.startswith("no") and types.get(name[2:]) in ("bool", bool):
                name, value = name[2:], "false"
            if name not in types:
                raise ConfigError(f"{path}: unknown flag --{name}.")
            kind = types[name]
            if kind in ("bool", bool):
                values[name] = value.lower() in ("", "true", "1")
            elif kind in ("int", int):
                values[name] = int(value)
            elif kind in ("float", float):
                values[name] = float(value)
            else:
                values[name] = value
    return values
