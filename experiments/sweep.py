"""Ablation sweeps: a grid of jaxnerf training + evaluation runs, gathered into one table.

    python -m experiments.sweep --flagfile=experiments/sweeps/smoke.flags
    python -m experiments.sweep --base=experiments/blender_cpu.flags \\
        --data_dir=../shared/data/nerf_synthetic/lego --sweep_dir=runs/sweeps/lego_L \\
        --grid=num_freqs_xyz=5,10,15 --seeds=0,1,2 --set=max_steps=1000 --eval_max_images=8

The runs are the product of the --grid axes (one Config field and its values each), the
--variant list (named sets of overrides, one axis) and the --seeds. Each run resolves to
a full Config: field defaults < --base flagfile < --set < its grid/variant values < its
seed. Every config is validated before anything trains. Without --base and --data_dir
the base is the demo preset on the built-in scene, as for `python -m jaxnerf.train`.

Run folders. Each run lives in <sweep_dir>/<name>__<hash>, for example
`num_freqs_xyz=4,num_fine_samples=0,seed=1__3fa9c2d1`. The name shows the swept values;
the hash (8 hex digits of SHA-256) identifies the whole resolved config, so a changed
--base or --set gives new folders instead of reusing runs trained otherwise. The hash
covers every field that changes what is trained or measured and leaves out where files
are and how often they are logged or saved (NOT_HASHED). Of data_dir it keeps only the
folder's name ("lego"): the same sweep hashes the same on every machine whatever the path
to the data, and runs on two scenes never share a folder. Fields at their defaults are
left out too, so a jaxnerf version that adds fields keeps the runs' names; a run whose
saved config.json differs from its config anyway (a changed default) is reported, not
reused.

Each run runs as subprocesses: `python -m jaxnerf.train --flagfile=<run>/run.flags`
(run.flags lists every field of the resolved config, so the run can be repeated by hand),
then `python -m jaxnerf.eval --train_dir=<run> --max_images=N`. Their output goes to
train.log and eval.log in the run folder. Children get JAX_COMPILATION_CACHE_DIR=
<sweep_dir>/jax_cache unless it is set, so the evaluations of a setting's seeds share
one compile, which on CPU is a good part of a short run.

Skipping and resuming. A run is finished when eval_test_<max_steps>/metrics.json exists
and sweep_run.json records that it was made with this --eval_max_images. Re-running the
same command skips finished runs, only evaluates runs whose training finished
(sweep_run.json records that too), and starts training again for the rest, which
jaxnerf.train resumes from the run's newest checkpoint. Ctrl-C or SIGTERM asks the
running trainers to save a checkpoint and stop. A lock file, inherited by the children,
keeps two sweeps (or a new sweep and the orphaned trainer of a `kill -9`-ed one) from
training one folder at once.

Reproducibility. Training randomness depends only on (seed, step), so on one machine the
same sweep gives identical metrics (steps, PSNR, SSIM), killed and resumed or not, in
sequence or with --parallel; only wall times and rays/s vary. Across machines the
metrics may differ in the last digits, growing with the steps: other jax/XLA versions
fuse and order floating-point reductions differently, CPU and GPU kernels differ, and the
number of CPU threads can change how XLA splits work. Compare numbers made by the same
software on the same kind of device.

Results: results.csv (one row per run), results_summary.csv (mean and sample std over
seeds per setting), results.md (both tables) and, with matplotlib, psnr_vs_<axis>.png.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import difflib
import hashlib
import itertools
import json
import math
import os
import pathlib
import shlex
import signal
import statistics
import string
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from concurrent import futures
from typing import Any

from absl import app, flags, logging

from jaxnerf import config as config_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, run_main

try:
    import fcntl
except ImportError:  # Windows has no flock: keeping one sweep per folder is then up to you.
    fcntl = None

# Fields the sweep sets itself, and the flag to use instead.
MANAGED_FIELDS = {
    "seed": "--seeds",
    "data_dir": "--data_dir",
    "train_dir": "--sweep_dir (each run gets its own folder)",
    "eval_at_end": "--eval_max_images (the sweep evaluates each run itself)",
    "eval_max_images": "--eval_max_images",
}

# Fields left out of a run's hash: where files are, how often they are logged or saved,
# and the rendering chunk. None changes the trained weights, and jaxnerf.train lets each
# change on resume with --allow_config_change, which the sweep passes (a test keeps this
# a subset of SAFE_TO_CHANGE_ON_RESUME), so a run stays the same run when they change.
# data_dir enters the hash by its folder name.
NOT_HASHED = frozenset(
    {
        "allow_config_change",
        "data_dir",
        "train_dir",
        "print_every",
        "checkpoint_every",
        "keep_checkpoints",
        "chunk",
        "eval_at_end",
        "eval_max_images",
        "coordinator_address",
        "num_processes",
        "process_id",
    }
)

STATUS_FILE = "sweep_run.json"
# Files each dataset format's scene folder holds, for a quick check before any run.
_SCENE_FILES = {
    "blender": ("transforms_train.json", "transforms_test.json"),
    "llff": ("poses_bounds.npy",),
}
HASH_LENGTH = 8
# Longer readable names are cut (the hash keeps them apart); file systems allow 255 bytes.
MAX_NAME_LENGTH = 150
_NAME_CHARS = frozenset(string.ascii_letters + string.digits + "._=,+-")
_LABEL_CHARS = frozenset(string.ascii_letters + string.digits + "._+-")
_TYPES = {"bool": bool, "int": int, "float": float, "str": str}
# Columns that are timings: they differ between identical runs.
TIMING_COLUMNS = ("train_seconds", "rays_per_sec")


# ---------------------------------------------------------------------------------------
# Parsing the sweep's flags.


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
            "Config in jaxnerf/config.py."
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


def read_base(path: str) -> dict[str, Any]:
    """The --base flagfile's values ({} without one)."""
    if not path:
        return {}
    if not os.path.isfile(path):
        raise ConfigError(
            f"--base={path}: no such flagfile (relative paths start at the current folder; "
            "run sweeps from the repository root)."
        )
    try:
        return config_lib.read_flagfile(path)
    except ValueError as e:
        raise ConfigError(f"--base={path}: bad value ({e}).") from None
    except ConfigError as e:
        raise ConfigError(f"--base: {e}") from None


def resolve_data_dir(data_dir: str) -> pathlib.Path:
    """The scene folder (absolute); '' is the built-in scene, generated once if missing."""
    if not data_dir:
        from jaxnerf import scene

        return scene.builtin_scene_dir().resolve()
    path = pathlib.Path(data_dir).expanduser().resolve()
    if not path.is_dir():
        raise ConfigError(f"--data_dir={data_dir}: no such folder.")
    return path


def check_scene(data_dir: pathlib.Path, datasets: set[str]) -> None:
    """Raises ConfigError when the scene folder lacks a file its dataset format needs.

    Only a quick look, so a wrong --data_dir fails before the first run and not in each
    run's log; the readers in jaxnerf.datasets check everything else.
    """
    for dataset in sorted(datasets):
        for name in _SCENE_FILES.get(dataset, ()):
            if not (data_dir / name).is_file():
                raise ConfigError(
                    f"--data_dir={data_dir}: no {name} there, which a {dataset!r} scene has; "
                    "pass a scene folder (or no --data_dir for the built-in scene)."
                )


# ---------------------------------------------------------------------------------------
# The plan: every run, named and validated.


def config_hash(config: Config) -> str:
    """HASH_LENGTH hex digits identifying what a run trains and measures.

    Hashes the scene's folder name and the fields that differ from their defaults, less
    NOT_HASHED: a jaxnerf version that adds a field keeps the names of existing runs.
    A changed default would then reuse a run trained with the old one, so the sweep also
    compares each run's saved config.json (config_conflict).
    """
    defaults = {f.name: f.default for f in config_lib.config_fields()}
    identity = {
        k: v
        for k, v in dataclasses.asdict(config).items()
        if k not in NOT_HASHED and v != defaults[k]
    }
    identity["scene"] = pathlib.Path(config.data_dir).name
    # Sorted compact JSON: floats as repr, so the text (and the hash) is the same anywhere.
    text = json.dumps(identity, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:HASH_LENGTH]


def folder_name(readable: str, digest: str) -> str:
    """'num_freqs_xyz=4,seed=1' + hash -> a safe folder name 'num_freqs_xyz=4,seed=1__<hash>'."""
    safe = "".join(c if c in _NAME_CHARS else "_" for c in readable)[:MAX_NAME_LENGTH]
    return f"{safe}__{digest}"


@dataclasses.dataclass(frozen=True)
class Run:
    """One training + evaluation run of a sweep.

    description: the swept values and seed, e.g. 'num_freqs_xyz=4,seed=1'.
    setting: its point label on each axis (the plan's axes, in order).
    config: the resolved config; train_dir is the run's folder.
    """

    description: str
    setting: tuple[str, ...]
    seed: int
    config: Config
    config_hash: str

    @property
    def run_dir(self) -> pathlib.Path:
        return pathlib.Path(self.config.train_dir)

    @property
    def name(self) -> str:
        return self.run_dir.name

    @property
    def metrics_path(self) -> pathlib.Path:
        return self.run_dir / f"eval_test_{self.config.max_steps}" / "metrics.json"


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated sweep: its folder, scene, axes and runs.

    eval_max_images: test images each evaluation renders (0: all).
    description: what sweep.json and results.md record about how the sweep was made.
    """

    sweep_dir: pathlib.Path
    data_dir: pathlib.Path
    axes: tuple[Axis, ...]
    runs: tuple[Run, ...]
    eval_max_images: int
    description: dict[str, Any]


def prepare(
    sweep_dir: str | os.PathLike,
    base: str = "",
    grid: Sequence[str] = (),
    variants: Sequence[str] = (),
    sets: Sequence[str] = (),
    seeds: str = "",
    data_dir: str = "",
    eval_max_images: int = 0,
) -> Plan:
    """Parses the sweep's flags into a Plan, validating every run's config.

    Raises ConfigError (naming the flag or the run) before anything is written.
    """
    if not str(sweep_dir):
        raise ConfigError(
            "--sweep_dir is required: the folder for the runs and results (runs/sweeps/x)."
        )
    if eval_max_images < 0:
        raise ConfigError(f"--eval_max_images must be >= 0 (0: all), got {eval_max_images}.")
    grid_axes = parse_grid(grid)
    variant_axis = parse_variants(variants, grid_axes)
    axes = ([variant_axis] if variant_axis else []) + grid_axes
    set_values = parse_sets(sets)
    seed_list = parse_seeds(seeds)
    base_values = read_base(base)
    data_dir = data_dir or base_values.get("data_dir", "")
    if not base and not data_dir:
        # As jaxnerf.train does: the built-in scene comes with the demo preset.
        base_values = dict(config_lib.DEMO_PRESET)
    scene_dir = resolve_data_dir(data_dir)
    swept = {name for axis in axes for point in axis.points for name, _ in point.overrides}
    for name in set_values:
        if name in swept:
            raise ConfigError(f"--set={name}=...: {name} is also swept; set it in one place.")

    common = {**base_values, **set_values}
    common.pop("train_dir", None)
    common.update(data_dir=str(scene_dir), eval_at_end=False, eval_max_images=eval_max_images)
    defaults = {f.name: f.default for f in config_lib.config_fields()}
    seed_list = seed_list if seed_list is not None else [common.get("seed", defaults["seed"])]
    root = pathlib.Path(sweep_dir).expanduser().resolve()

    runs: list[Run] = []
    by_hash: dict[str, str] = {}
    for combo in itertools.product(*(axis.points for axis in axes)):
        for seed in seed_list:
            values = dict(common)
            for point in combo:
                values.update(point.overrides)
            values["seed"] = seed
            description = ",".join([p.name_part for p in combo] + [f"seed={seed}"])
            try:
                config = Config(**values).validate()
            except ConfigError as e:
                raise ConfigError(f"Run {description}: {e}") from None
            digest = config_hash(config)
            if digest in by_hash:
                raise ConfigError(
                    f"Runs {by_hash[digest]} and {description} have the same config; "
                    "drop one of the values."
                )
            by_hash[digest] = description
            train_dir = root / folder_name(description, digest)
            config = dataclasses.replace(config, train_dir=str(train_dir))
            setting = tuple(p.label for p in combo)
            runs.append(Run(description, setting, seed, config, digest))

    check_scene(scene_dir, {run.config.dataset for run in runs})
    record = {
        "base": base or ("(the demo preset)" if not data_dir else "(Config defaults)"),
        "sets": list(sets),
        "grid": list(grid),
        "variants": list(variants),
        "seeds": seed_list,
        "scene": scene_dir.name,
        "eval_max_images": eval_max_images,
    }
    return Plan(
        sweep_dir=root,
        data_dir=scene_dir,
        axes=tuple(axes),
        runs=tuple(runs),
        eval_max_images=eval_max_images,
        description=record,
    )


# ---------------------------------------------------------------------------------------
# Run state on disk.


def _write_json(path: pathlib.Path, value: Any) -> None:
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
        f"# The full config of sweep run {run.description}, written by experiments/sweep.py.",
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


class _RunLock:
    """An exclusive flock on <run_dir>/.lock, held while the sweep works on the run.

    The children inherit the descriptor, so the lock lasts until the sweep and its
    trainer have both exited: a second sweep never trains a folder an orphan still uses.
    """

    def __init__(self, run_dir: pathlib.Path):
        self.fd = os.open(run_dir / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        self.acquired = True
        if fcntl is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                self.acquired = False

    def __enter__(self) -> _RunLock:
        return self

    def __exit__(self, *exc_info: object) -> None:
        os.close(self.fd)


# ---------------------------------------------------------------------------------------
# Running.


def child_env(sweep_dir: pathlib.Path) -> dict[str, str]:
    """The environment of train/eval: unbuffered output, a shared compilation cache."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"  # Progress lines reach the log as they are printed.
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(sweep_dir / "jax_cache"))
    return env


def _elapsed(seconds: float) -> str:
    return str(datetime.timedelta(seconds=int(seconds)))


class Sweeper:
    """Works through a plan's runs, `parallel` at a time, and stops them on a signal."""

    def __init__(self, plan: Plan, parallel: int = 1):
        self.plan = plan
        self.parallel = parallel
        self.stop = threading.Event()
        self.env = child_env(plan.sweep_dir)
        self._live: set[subprocess.Popen] = set()
        self._live_lock = threading.Lock()
        self._print_lock = threading.Lock()
        self._start = time.monotonic()

    def say(self, index: int, run: Run, message: str) -> None:
        prefix = f"[{index}/{len(self.plan.runs)} {_elapsed(time.monotonic() - self._start)}]"
        with self._print_lock:
            print(f"{prefix} {run.description}: {message}", flush=True)

    def run_all(self) -> dict[str, str]:
        """Runs every unfinished run; returns run name -> outcome.

        Outcomes: 'skipped' (finished before), 'done', 'failed', 'busy' (another process
        holds the run), 'interrupted' (stopped by a signal; resumable), 'not started'
        (pending when a signal came).
        """
        handled = [signal.SIGINT, signal.SIGTERM] + (
            [signal.SIGHUP] if hasattr(signal, "SIGHUP") else []
        )
        previous = {sig: signal.signal(sig, self._interrupt) for sig in handled}
        try:
            with futures.ThreadPoolExecutor(max_workers=self.parallel) as pool:
                jobs = {
                    pool.submit(self.run_one, i + 1, run): run
                    for i, run in enumerate(self.plan.runs)
                }
                return {jobs[job].name: job.result() for job in futures.as_completed(jobs)}
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _interrupt(self, signum: int, frame: object) -> None:
        first = not self.stop.is_set()
        self.stop.set()
        with self._live_lock:
            live = list(self._live)
        # Children run in their own session, so only the sweep sees a terminal's Ctrl-C;
        # one SIGTERM each makes a trainer checkpoint and exit, a second one stops it now.
        for proc in live:
            try:
                proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        name = signal.Signals(signum).name
        if first:
            print(
                f"{name}: stopping {len(live)} running process(es) after a checkpoint and "
                "starting no more runs; re-run the same command to resume.",
                flush=True,
            )
        else:
            print(f"{name} again: asking the running processes to stop now.", flush=True)

    def run_one(self, index: int, run: Run) -> str:
        """Trains (or resumes) and evaluates one run unless it is finished; its outcome."""
        max_images = self.plan.eval_max_images
        conflict = config_conflict(run)
        if conflict:
            self.say(index, run, f"failed: {conflict}")
            return "failed"
        if is_finished(run, max_images):
            self.say(index, run, f"skipped, finished ({run.metrics_path.parent.name})")
            return "skipped"
        if self.stop.is_set():
            return "not started"
        run.run_dir.mkdir(parents=True, exist_ok=True)
        with _RunLock(run.run_dir) as lock:
            if not lock.acquired:
                self.say(index, run, f"busy: another process is working in {run.run_dir}")
                return "busy"
            status = read_status(run)
            status.update(name=run.name, config_hash=run.config_hash)
            if not status.get("trained"):
                flagfile = write_run_flags(run)
                checkpoints = run.run_dir / "checkpoints"
                resuming = checkpoints.is_dir() and any(checkpoints.iterdir())
                log = run.run_dir / "train.log"
                how = "resuming training from its checkpoint" if resuming else "training"
                self.say(index, run, f"{how} (log: {log})")
                # The sweep compares the hashed fields itself (config_conflict); the
                # others may change between sweeps, as NOT_HASHED says.
                command = [
                    sys.executable,
                    "-m",
                    "jaxnerf.train",
                    f"--flagfile={flagfile}",
                    "--allow_config_change",
                ]
                returncode, seconds = self._call(index, run, command, log, lock.fd)
                # Every attempt counts towards the run's train time, a stopped one too.
                status["train_seconds"] = status.get("train_seconds", 0.0) + seconds
                status["trained"] = returncode == 0
                _write_json(run.run_dir / STATUS_FILE, status)
                if returncode != 0:
                    return self._failed(index, run, returncode, log)
            # Unrecorded until it is done: metrics.json may be replaced by then.
            status.pop("eval_max_images", None)
            _write_json(run.run_dir / STATUS_FILE, status)
            log = run.run_dir / "eval.log"
            which = f"the first {max_images}" if max_images else "all"
            self.say(index, run, f"evaluating on {which} test images")
            command = [
                sys.executable,
                "-m",
                "jaxnerf.eval",
                f"--train_dir={run.run_dir}",
                f"--data_dir={self.plan.data_dir}",
                f"--max_images={self.plan.eval_max_images}",
            ]
            returncode, seconds = self._call(index, run, command, log, lock.fd)
            if returncode != 0:
                if not self.stop.is_set():
                    # Train again next time: on a complete run that is a quick no-op, and
                    # it restores a checkpoint the evaluation may have found missing.
                    status["trained"] = False
                    _write_json(run.run_dir / STATUS_FILE, status)
                return self._failed(index, run, returncode, log)
            status.update(eval_seconds=seconds, eval_max_images=max_images)
            _write_json(run.run_dir / STATUS_FILE, status)
        metrics = read_eval(run)
        if metrics is None or not is_finished(run, max_images):
            self.say(index, run, f"failed: the evaluation wrote no {run.metrics_path}")
            return "failed"
        self.say(
            index,
            run,
            f"done: test PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.4f} "
            f"(train {status.get('train_seconds', 0.0):.0f} s)",
        )
        return "done"

    def _failed(self, index: int, run: Run, returncode: int, log: pathlib.Path) -> str:
        if self.stop.is_set():
            self.say(index, run, "stopped; re-run the sweep to resume it")
            return "interrupted"
        lines = [line for line in log.read_text().splitlines() if line.strip()]
        last = lines[-1].strip() if lines else ""
        self.say(index, run, f"failed (exit {returncode}): {last} [see {log}]")
        return "failed"

    def _call(
        self, index: int, run: Run, command: list[str], log_path: pathlib.Path, lock_fd: int
    ) -> tuple[int, float]:
        """Runs a child with its output in log_path; returns (exit code, seconds)."""
        start = time.monotonic()
        with open(log_path, "a") as log:
            stamp = datetime.datetime.now().isoformat(timespec="seconds")
            log.write(f"# {stamp} $ {shlex.join(command)}\n")
            log.flush()
            with self._live_lock:
                # Checked under the lock the signal handler takes, so no child starts
                # unseen after a stop request.
                if self.stop.is_set():
                    return 130, 0.0
                proc = subprocess.Popen(
                    command,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                    env=self.env,
                    start_new_session=True,
                    pass_fds=(lock_fd,),
                )
                self._live.add(proc)
            try:
                assert proc.stdout is not None
                for line in proc.stdout:
                    log.write(line)
                    log.flush()
                    if line.startswith(("step ", "[eval")):
                        self.say(index, run, line.rstrip())
                returncode = proc.wait()
            finally:
                with self._live_lock:
                    self._live.discard(proc)
        return returncode, time.monotonic() - start


# ---------------------------------------------------------------------------------------
# Results.


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What one run produced (None where it has not finished)."""

    run: Run
    finished: bool
    steps: int | None
    psnr: float | None
    ssim: float | None
    train_seconds: float | None
    rays_per_sec: float | None


def collect_results(plan: Plan) -> list[RunResult]:
    """Reads every run's results from its folder, finished earlier or just now alike."""
    results = []
    for run in plan.runs:
        finished = is_finished(run, plan.eval_max_images) and not config_conflict(run)
        metrics = read_eval(run) if finished else None
        seconds = read_status(run).get("train_seconds")
        results.append(
            RunResult(
                run=run,
                finished=finished,
                steps=metrics["step"] if metrics else None,
                psnr=metrics["psnr"] if metrics else None,
                ssim=metrics["ssim"] if metrics else None,
                train_seconds=seconds if isinstance(seconds, int | float) else None,
                rays_per_sec=median_rays_per_sec(run),
            )
        )
    return results


@dataclasses.dataclass(frozen=True)
class SettingSummary:
    """Mean and sample std over the finished seeds of one setting (std None below 2)."""

    setting: tuple[str, ...]
    num_runs: int
    num_finished: int
    psnr_mean: float | None
    psnr_std: float | None
    ssim_mean: float | None
    ssim_std: float | None
    train_seconds_mean: float | None
    rays_per_sec_mean: float | None


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else None


def summarize(results: Sequence[RunResult]) -> list[SettingSummary]:
    """One SettingSummary per setting, in the plan's order."""
    groups: dict[tuple[str, ...], list[RunResult]] = {}
    for result in results:
        groups.setdefault(result.run.setting, []).append(result)
    summaries = []
    for setting, group in groups.items():
        done = [r for r in group if r.finished]
        psnr = _mean_std([r.psnr for r in done])
        ssim = _mean_std([r.ssim for r in done])
        seconds = _mean_std([r.train_seconds for r in done if r.train_seconds is not None])
        rays = _mean_std([r.rays_per_sec for r in done if r.rays_per_sec is not None])
        summaries.append(
            SettingSummary(setting, len(group), len(done), *psnr, *ssim, seconds[0], rays[0])
        )
    return summaries


def _csv_number(value: float | None, digits: int | None = None) -> str:
    if value is None:
        return ""
    return repr(float(value)) if digits is None else f"{value:.{digits}f}"


def _cell(mean: float | None, std: float | None, digits: int) -> str:
    if mean is None:
        return "-"
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def write_tables(
    plan: Plan, results: Sequence[RunResult], summaries: Sequence[SettingSummary], command: str
) -> list[pathlib.Path]:
    """Writes results.csv, results_summary.csv and results.md; returns their paths.

    CSV numbers of metrics are written in full (repr) so two sweeps compare exactly.
    """
    axis_names = [axis.name for axis in plan.axes]
    runs_csv = plan.sweep_dir / "results.csv"
    with open(runs_csv, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["run", *axis_names, "seed", "finished", "steps", "psnr", "ssim", *TIMING_COLUMNS]
        )
        for r in results:
            writer.writerow(
                [
                    r.run.name,
                    *r.run.setting,
                    r.run.seed,
                    "yes" if r.finished else "no",
                    r.steps if r.steps is not None else "",
                    _csv_number(r.psnr),
                    _csv_number(r.ssim),
                    _csv_number(r.train_seconds, 1),
                    _csv_number(r.rays_per_sec, 0),
                ]
            )
    summary_csv = plan.sweep_dir / "results_summary.csv"
    with open(summary_csv, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [*axis_names, "runs", "finished", "psnr_mean", "psnr_std", "ssim_mean", "ssim_std"]
            + ["train_seconds_mean", "rays_per_sec_mean"]
        )
        for s in summaries:
            writer.writerow(
                [*s.setting, s.num_runs, s.num_finished]
                + [_csv_number(v) for v in (s.psnr_mean, s.psnr_std, s.ssim_mean, s.ssim_std)]
                + [_csv_number(s.train_seconds_mean, 1), _csv_number(s.rays_per_sec_mean, 0)]
            )

    finished = sum(r.finished for r in results)
    which = f"the first {plan.eval_max_images}" if plan.eval_max_images else "all"
    d = plan.description
    lines = [
        "# Sweep results",
        "",
        f"    {command}",
        "",
        f"Scene `{d['scene']}`; base `{d['base']}`; "
        f"overrides `{' '.join(d['sets']) or '(none)'}`; seeds {d['seeds']}; "
        f"test PSNR/SSIM on {which} test images. "
        f"{finished} of {len(results)} runs finished.",
        "Train s is the wall time of the training processes, rays/s the median of the "
        "logged rates: timings, which vary between identical runs.",
        "",
        "## Mean over seeds (± sample std)",
        "",
    ]
    lines += _md_table(
        [*axis_names, "seeds", "test PSNR", "test SSIM", "train s", "train rays/s"],
        [
            [
                *s.setting,
                f"{s.num_finished}/{s.num_runs}",
                _cell(s.psnr_mean, s.psnr_std, 2),
                _cell(s.ssim_mean, s.ssim_std, 4),
                _cell(s.train_seconds_mean, None, 0),
                _cell(s.rays_per_sec_mean, None, 0),
            ]
            for s in summaries
        ],
    )
    lines += ["", "## Runs", ""]
    lines += _md_table(
        ["run", "seed", "steps", "test PSNR", "test SSIM", "train s", "train rays/s"],
        [
            [
                f"`{r.run.name}`",
                str(r.run.seed),
                str(r.steps) if r.steps is not None else "-",
                _cell(r.psnr, None, 2),
                _cell(r.ssim, None, 4),
                _cell(r.train_seconds, None, 0),
                _cell(r.rays_per_sec, None, 0),
            ]
            for r in results
        ],
    )
    pngs = sorted(p.name for p in plan.sweep_dir.glob("psnr_vs_*.png"))
    if pngs:
        lines += ["", "## Plots", ""] + [f"![{name}]({name})" for name in pngs]
    report = plan.sweep_dir / "results.md"
    report.write_text("\n".join(lines) + "\n")
    return [runs_csv, summary_csv, report]


def write_plots(plan: Plan, summaries: Sequence[SettingSummary]) -> list[pathlib.Path] | None:
    """PSNR against each axis, one line per setting of the other axes (None: no matplotlib).

    Error bars show the sample std over seeds where a point has two or more.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")  # Files only: no display needed.
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    written = []
    for k, axis in enumerate(plan.axes):
        others = [a for j, a in enumerate(plan.axes) if j != k]
        order = [p.label for p in axis.points]
        lines: dict[tuple[str, ...], list[tuple[float, float, float]]] = {}
        for s in summaries:
            if s.psnr_mean is None:
                continue
            x = float(s.setting[k]) if axis.numeric else float(order.index(s.setting[k]))
            key = s.setting[:k] + s.setting[k + 1 :]
            lines.setdefault(key, []).append((x, s.psnr_mean, s.psnr_std or 0.0))
        if not lines:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for j, (key, points) in enumerate(lines.items()):
            points.sort()
            label = ", ".join(f"{a.name}={v}" for a, v in zip(others, key, strict=True))
            # Categories have no order to draw lines along; side by side, the error bars
            # of the lines stay apart.
            shift = 0.0 if axis.numeric else 0.08 * (j - (len(lines) - 1) / 2)
            ax.errorbar(
                [p[0] + shift for p in points],
                [p[1] for p in points],
                yerr=[p[2] for p in points],
                marker="o",
                linestyle="-" if axis.numeric else "none",
                capsize=3,
                label=label or None,
            )
        if axis.numeric:
            ax.set_xticks(sorted({p[0] for points in lines.values() for p in points}))
        else:
            ax.set_xticks(range(len(order)), order, rotation=30 if len(order) > 4 else 0)
        ax.set_xlabel(axis.name)
        ax.set_ylabel("test PSNR (dB)")
        ax.set_title(f"{plan.description['scene']}: test PSNR against {axis.name}")
        ax.grid(alpha=0.3)
        if len(lines) > 1:
            ax.legend(fontsize="small")
        fig.tight_layout()
        path = plan.sweep_dir / f"psnr_vs_{axis.name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def write_results(plan: Plan, command: str) -> tuple[list[pathlib.Path], str | None]:
    """Writes the tables and plots; returns (paths written, a note when plots are missing)."""
    results = collect_results(plan)
    summaries = summarize(results)
    note = None
    plots = write_plots(plan, summaries)
    if plots is None:
        note = "matplotlib is not installed: wrote the tables only (pip install matplotlib)."
    tables = write_tables(plan, results, summaries, command)
    return tables + (plots or []), note


# ---------------------------------------------------------------------------------------
# The app.


def define_flags() -> None:
    flags.DEFINE_string(
        "base", "", "Flagfile of the runs' shared config (e.g. experiments/blender_cpu.flags)."
    )
    flags.DEFINE_multi_string(
        "grid", [], "A swept field and its values, e.g. num_freqs_xyz=0,4,10 (repeatable)."
    )
    flags.DEFINE_multi_string(
        "variant",
        [],
        "One point of the variant axis: [label:]field=value,field=value (repeatable; "
        "'' or 'label:' is the base).",
    )
    flags.DEFINE_multi_string(
        "set", [], "A config override for every run, e.g. max_steps=300 (repeatable)."
    )
    flags.DEFINE_string("seeds", "", "Seeds of each setting, e.g. 0,1,2 (empty: the base's).")
    flags.DEFINE_string("sweep_dir", "", "Folder for the runs and results (required).")
    flags.DEFINE_string("data_dir", "", "Scene folder (empty: --base's, else the built-in one).")
    flags.DEFINE_integer("eval_max_images", 0, "Test images evaluated per run (0: all).")
    flags.DEFINE_integer("parallel", 1, "Runs at a time (each its own processes).")
    flags.DEFINE_bool("dry_run", False, "List the runs and their state, then exit.")


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise ConfigError(f"Unexpected arguments {argv[1:]}; flags look like --name=value.")
    FLAGS = flags.FLAGS
    if not FLAGS["verbosity"].present:
        # Keep stdout for progress: matplotlib logs its font cache at INFO.
        logging.set_verbosity(logging.WARNING)
    if FLAGS.parallel < 1:
        raise ConfigError(f"--parallel must be >= 1, got {FLAGS.parallel}.")
    plan = prepare(
        sweep_dir=FLAGS.sweep_dir,
        base=FLAGS.base,
        grid=FLAGS.grid,
        variants=FLAGS.variant,
        sets=FLAGS["set"].value,
        seeds=FLAGS.seeds,
        data_dir=FLAGS.data_dir,
        eval_max_images=FLAGS.eval_max_images,
    )
    command = shlex.join(["python", "-m", "experiments.sweep", *sys.argv[1:]])
    print(
        f"Sweep of {len(plan.runs)} runs on {plan.data_dir} in {plan.sweep_dir} "
        f"({FLAGS.parallel} at a time)",
        flush=True,
    )
    if FLAGS.dry_run:
        for i, run in enumerate(plan.runs, 1):
            state = "finished" if is_finished(run, plan.eval_max_images) else "to run"
            print(f"  {i}/{len(plan.runs)} {run.name}  [{state}]")
        return
    try:
        plan.sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"Cannot create --sweep_dir {plan.sweep_dir} ({e}).") from None
    _write_json(
        plan.sweep_dir / "sweep.json",
        {**plan.description, "command": command, "runs": [r.name for r in plan.runs]},
    )
    outcomes = Sweeper(plan, FLAGS.parallel).run_all()
    written, note = write_results(plan, command)
    counts = {o: list(outcomes.values()).count(o) for o in sorted(set(outcomes.values()))}
    print(
        "Sweep: "
        + ", ".join(f"{n} {o}" for o, n in counts.items())
        + f". Results: {', '.join(p.name for p in written)} in {plan.sweep_dir}"
    )
    if note:
        print(note)
    if {"interrupted", "not started"} & set(outcomes.values()):
        sys.exit(130)
    if {"failed", "busy"} & set(outcomes.values()):
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
