"""What the reports read from a run folder's name and files, for every report alike.

A sweep names its runs by their swept values, `scene=lego,variant=no_h,seed=0__<hash>`
(jaxnerf/sweep/plan.py); evaluations write eval_test_<step>/metrics.json.
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any

from jaxnerf import config as config_lib
from jaxnerf.errors import ConfigError

# Config fields that say where files are or how often to log or save, not what is
# trained or measured (those a resume may change, but the step count and the ray
# grouping): the runs of one setting may differ in these, and in the seed.
NOT_A_SETTING = (config_lib.SAFE_TO_CHANGE_ON_RESUME - {"max_steps", "group_rays"}) | {"seed"}


def variant_label(run_dir: pathlib.Path) -> str | None:
    """The sweep's variant label in a run folder's name, or None:
    'scene=lego,variant=no_h,seed=0__1a2b3c4d' -> 'no_h'."""
    for part in run_dir.name.split("__")[0].split(","):
        key, _, value = part.partition("=")
        if key == "variant" and value:
            return value
    return None


def folder_list(pieces: list[str]) -> list[str]:
    """A list flag's values as folders: absl splits at every comma, and a sweep's run
    folders have commas in their names ('variant=no_h,seed=0__1a2b3c4d'), so pieces are
    joined back wherever together, and not apart, they name an existing folder.
    ['a', 'variant=x', 'seed=0__12', 'b'] -> ['a', 'variant=x,seed=0__12', 'b'] when that
    folder exists; pieces that name none stay apart (their reader says so)."""
    folders, start = [], 0
    while start < len(pieces):
        end = start + 1
        if not pathlib.Path(pieces[start]).expanduser().is_dir():
            for stop in range(start + 2, len(pieces) + 1):
                if pathlib.Path(",".join(pieces[start:stop])).expanduser().is_dir():
                    end = stop
                    break
        folders.append(",".join(pieces[start:end]))
        start = end
    return folders


def sweep_run_dirs(sweep_dir: str) -> list[pathlib.Path]:
    """The run folders (those holding a config.json) of --sweep_dir, by name; ConfigError
    for a folder that is none or holds no runs."""
    folder = pathlib.Path(sweep_dir).expanduser()
    if not folder.is_dir():
        raise ConfigError(f"--sweep_dir={sweep_dir}: no such folder.")
    inside = sorted(p for p in folder.iterdir() if (p / "config.json").is_file())
    if not inside:
        raise ConfigError(f"--sweep_dir={sweep_dir}: no run folders (with a config.json) in it.")
    return inside


def config_defaults() -> dict[str, Any]:
    """Every Config field's default: a saved config.json written before a field existed
    reads as that default."""
    return {f.name: f.default for f in config_lib.config_fields()}


def run_setting(config: dict[str, Any]) -> dict[str, Any]:
    """What a saved config trains and measures: its fields, defaults filled in, but for
    NOT_A_SETTING (so the runs of one setting and seeds compare equal)."""
    resolved = {**config_defaults(), **config}
    return {k: v for k, v in resolved.items() if k not in NOT_A_SETTING}


def is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def newest_test_metrics(run_dir: pathlib.Path) -> tuple[int, dict[str, Any]] | None:
    """(step, metrics.json) of the run's newest readable eval_test_<step> with finite
    PSNR and SSIM, or None. A half-written or damaged one gives way to an older one."""
    found = []
    for path in run_dir.glob("eval_test_*/metrics.json"):
        step_text = path.parent.name.removeprefix("eval_test_")
        if step_text.isdigit():
            found.append((int(step_text), path))
    for step, path in sorted(found, reverse=True):
        try:
            metrics = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(metrics, dict) and all(
            is_finite_number(metrics.get(k)) for k in ("psnr", "ssim")
        ):
            return step, metrics
    return None


def log_rows(run_dir: pathlib.Path) -> tuple[dict[str, Any], ...]:
    """The rows of the run's metrics.jsonl (none without one), skipping a line cut by a
    kill."""
    try:
        text = (run_dir / "metrics.jsonl").read_text()
    except OSError:
        return ()
    rows = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return tuple(rows)


def training_seconds(run_dir: pathlib.Path) -> float | None:
    """The training time of the run's last attempt (metrics.jsonl's newest
    attempt_seconds: compilation in, validation renders out), or None without one."""
    seconds = [row["attempt_seconds"] for row in log_rows(run_dir)
               if is_finite_number(row.get("attempt_seconds"))]  # fmt: skip
    return float(seconds[-1]) if seconds else None
