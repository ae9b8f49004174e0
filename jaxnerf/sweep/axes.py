"""Parsing the swept values: --grid axes, --variant points, --set overrides and --seeds.

Each flag's text becomes typed Config values (by the field's type), checked against the
Config fields a sweep may set; an Axis holds the Points (labels, name parts, overrides)
that plan.py multiplies into runs.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import string
from collections.abc import Sequence
from typing import Any

from jaxnerf import config as config_lib
from jaxnerf.errors import ConfigError

# Fields the sweep sets itself, and the flag to use instead.
MANAGED_FIELDS = {
    "seed": "--seeds",
    "data_dir": "--data_dir (one scene), --scenes or --scenes_dir (several)",
    "train_dir": "--sweep_dir (each run gets its own folder)",
    "eval_at_end": "--eval_max_images (the sweep evaluates each run itself)",
    "eval_max_images": "--eval_max_images",
}
_LABEL_CHARS = frozenset(string.ascii_letters + string.digits + "._+-")
_TYPES = {"bool": bool, "int": int, "float": float, "str": str}


def field_types() -> dict[str, type]:
    """Config field name -> its Python type (bool, int, float or str)."""
    return {
        f.name: _TYPES[f.type] if isinstance(f.type, str) else f.type
        for f in config_lib.config_fields()
    }


def format_value(value: Any) -> str:
    """A config value as run names, tables and flagfiles write it (round-trips exactly)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def check_field(name: str, flag: str) -> None:
    """Raises ConfigError unless `name` is a Config field a sweep may set."""
    if name in MANAGED_FIELDS:
        raise ConfigError(f"{flag}: {name} is set by the sweep; use {MANAGED_FIELDS[name]}.")
    types = field_types()
    if name not in types:
        close = difflib.get_close_matches(name, list(types), n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ConfigError(
            f"{flag}: unknown config field {name!r}{hint}; the fields are those of "
            "Config (python -m jaxnerf.train --helpfull lists them)."
        )


def parse_value(name: str, text: str, flag: str) -> Any:
    """Parses `text` by the type of Config field `name`; bools take true/false/1/0."""
    kind = field_types()[name]
    text = text.strip()
    if kind is bool:
        lowered = text.lower()
        if lowered in ("true", "1"):
            return True
        if lowered in ("false", "0"):
            return False
        raise ConfigError(f"{flag}: {text!r} is not a bool for {name} (use true, false, 1 or 0).")
    if kind is int:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{flag}: {text!r} is not an integer ({name} is an int).") from None
    if kind is float:
        try:
            value = float(text)
        except ValueError:
            raise ConfigError(f"{flag}: {text!r} is not a number ({name} is a float).") from None
        if not math.isfinite(value):
            raise ConfigError(f"{flag}: {name} must be finite, got {text!r}.")
        return value
    return text


def parse_assignment(spec: str, flag: str) -> tuple[str, Any]:
    """'name=value' -> (name, typed value)."""
    name, has_equals, text = spec.partition("=")
    name = name.strip()
    if not has_equals or not name:
        raise ConfigError(f"{flag}: expected name=value, e.g. max_steps=300.")
    check_field(name, flag)
    return name, parse_value(name, text, flag)


@dataclasses.dataclass(frozen=True)
class Point:
    """One value of an axis.

    label: how tables and plots show it ("4", "true", "no_pe").
    name_part: how run folder names show it ("num_freqs_xyz=4", "variant=no_pe").
    overrides: the Config fields it sets, as (name, value) pairs.
    """

    label: str
    name_part: str
    overrides: tuple[tuple[str, Any], ...]


@dataclasses.dataclass(frozen=True)
class Axis:
    """A swept dimension: one Config field (a --grid flag) or the --variant list.

    numeric: whether the labels are numbers, plotted on a numeric x axis.
    """

    name: str
    points: tuple[Point, ...]
    numeric: bool


def parse_grid(specs: Sequence[str]) -> list[Axis]:
    """--grid flags ('name=v1,v2,...', one per field) -> one Axis each, in order."""
    axes: list[Axis] = []
    for spec in specs:
        flag = f"--grid={spec}"
        name, has_equals, values_text = spec.partition("=")
        name = name.strip()
        if not has_equals or not name:
            raise ConfigError(f"{flag}: expected name=value1,value2,... e.g. num_freqs_xyz=0,4.")
        check_field(name, flag)
        if any(axis.name == name for axis in axes):
            raise ConfigError(
                f"{flag}: {name} is swept by an earlier --grid; list its values once."
            )
        texts = values_text.split(",")
        if any(not text.strip() for text in texts):
            raise ConfigError(f"{flag}: empty value; separate the values by single commas.")
        values = [parse_value(name, text, flag) for text in texts]
        if len(set(values)) != len(values):
            raise ConfigError(f"{flag}: a value is listed twice.")
        points = tuple(
            Point(format_value(v), f"{name}={format_value(v)}", ((name, v),)) for v in values
        )
        axes.append(Axis(name, points, numeric=field_types()[name] in (int, float)))
    return axes


def parse_variants(specs: Sequence[str], grid_axes: Sequence[Axis]) -> Axis | None:
    """--variant flags ('[label:]name=value,name=value', '' = the base) -> one Axis."""
    if not specs:
        return None
    gridded = {axis.name for axis in grid_axes}
    points: list[Point] = []
    for spec in specs:
        flag = f"--variant={spec}"
        head, has_colon, rest = spec.partition(":")
        label, body = (head.strip(), rest) if has_colon and "=" not in head else ("", spec)
        if has_colon and "=" not in head and not (label and set(label) <= _LABEL_CHARS):
            raise ConfigError(f"{flag}: a label holds letters, digits and ._+- only.")
        overrides: dict[str, Any] = {}
        if body.strip():
            for part in body.split(","):
                name, value = parse_assignment(part, flag)
                if name in overrides:
                    raise ConfigError(f"{flag}: {name} is set twice.")
                if name in gridded:
                    raise ConfigError(f"{flag}: {name} is also swept by --grid; sweep it once.")
                overrides[name] = value
        text = ",".join(f"{k}={format_value(v)}" for k, v in overrides.items())
        if label:
            point = Point(label, f"variant={label}", tuple(overrides.items()))
        else:
            point = Point(text or "base", text or "variant=base", tuple(overrides.items()))
        for other in points:
            if other.label == point.label:
                raise ConfigError(f"{flag}: the label {point.label!r} is used twice.")
            if dict(other.overrides) == overrides:
                raise ConfigError(f"{flag}: same overrides as variant {other.label!r}.")
        points.append(point)
    return Axis("variant", tuple(points), numeric=False)


def parse_sets(specs: Sequence[str]) -> dict[str, Any]:
    """--set flags ('name=value') -> {name: typed value}, the overrides of every run."""
    values: dict[str, Any] = {}
    for spec in specs:
        flag = f"--set={spec}"
        name, value = parse_assignment(spec, flag)
        if name in values:
            raise ConfigError(f"{flag}: {name} is set by an earlier --set.")
        values[name] = value
    return values


def parse_seeds(text: str) -> list[int] | None:
    """--seeds='0,1,2' -> [0, 1, 2]; '' -> None (the base config's seed)."""
    if not text.strip():
        return None
    seeds: list[int] = []
    for part in text.split(","):
        try:
            seed = int(part)
        except ValueError:
            raise ConfigError(
                f"--seeds={text}: {part.strip()!r} is not an integer; list seeds like 0,1,2."
            ) from None
        if seed < 0 or seed in seeds:
            raise ConfigError(f"--seeds={text}: seeds must be distinct and >= 0.")
        seeds.append(seed)
    return seeds
