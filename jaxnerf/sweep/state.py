"""A run's state on disk: its sweep_run.json record, its metrics and its run.flags.

What the runner writes and the results read back: whether a run is trained and
evaluated, whether its saved config still matches, and its logged training rate.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import statistics
from typing import Any

from jaxnerf import config as config_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.sweep.axes import format_value
from jaxnerf.sweep.plan import NOT_HASHED, Run

STATUS_FILE = "sweep_run.json"


def write_json(path: pathlib.Path, value: Any) -> None:
    """Writes atomically (temp file, then rename), so a kill never leaves half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_status(run: Run) -> dict[str, Any]:
    """The run's sweep_run.json: {'trained': bool, 'train_seconds': ..., ...} or {}."""
    try:
        status = json.loads((run.run_dir / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return status if isinstance(status, dict) else {}


def read_eval(run: Run) -> dict[str, Any] | None:
    """The run's final-step test metrics, or None while they are not written."""
    try:
        metrics = json.loads(run.metrics_path.read_text())
    except (OSError, ValueError):
        return None
    return metrics if isinstance(metrics, dict) else None


def is_finished(run: Run, eval_max_images: int) -> bool:
    """Whether the run has test metrics for its last step, made with this --eval_max_images.

    The sweep records the --eval_max_images of each evaluation in sweep_run.json, so a
    sweep asking for another number of test images evaluates again (without training).
    """
    metrics = read_eval(run)
    return (
        metrics is not None
        and metrics.get("step") == run.config.max_steps
        and read_status(run).get("eval_max_images") == eval_max_images
    )


def config_conflict(run: Run) -> str | None:
    """Why the run's saved config.json is not the run's config (None: it is, or none yet).

    Compares the fields outside NOT_HASHED, e.g. after a default changed in jaxnerf.
    """
    path = run.run_dir / "config.json"
    if not path.is_file():
        return None
    try:
        saved = Config.load(path)
    except ConfigError as e:
        return str(e)
    differing = [
        f"{f.name} (saved {getattr(saved, f.name)!r}, now {getattr(run.config, f.name)!r})"
        for f in config_lib.config_fields()
        if f.name not in NOT_HASHED and getattr(saved, f.name) != getattr(run.config, f.name)
    ]
    if not differing:
        return None
    return (
        f"{run.run_dir} was trained with other values: {'; '.join(differing)}. "
        "Move that folder away to train the run again."
    )


def write_run_flags(run: Run) -> pathlib.Path:
    """Writes run.flags: every field of the run's config, for jaxnerf.train --flagfile."""
    path = run.run_dir / "run.flags"
    lines = [
        f"# The full config of sweep run {run.description}, written by python -m jaxnerf.sweep.",
        f"# Repeat it: python -m jaxnerf.train --flagfile={path}",
    ]
    lines += [f"--{k}={format_value(v)}" for k, v in dataclasses.asdict(run.config).items()]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path


def median_rays_per_sec(run: Run) -> float | None:
    """Median train rays/s over the rows of metrics.jsonl (None before any)."""
    try:
        lines = (run.run_dir / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return None
    by_step: dict[Any, Any] = {}
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue  # A line cut short by a kill.
        # A resumed run logs again the steps after its checkpoint: keep the last of each.
        if isinstance(row, dict):
            by_step[row.get("step")] = row.get("rays_per_sec")
    values = [v for v in by_step.values() if isinstance(v, int | float) and math.isfinite(v)]
    return statistics.median(values) if values else None
