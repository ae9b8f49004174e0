"""The plan of a sweep: every run, named, hashed and validated before anything trains.

Holds the Run and Plan records, the config hash and folder names that identify a run on
disk, and prepare(), which turns the sweep's flags into a Plan: the product of its axes
(--scenes or --scenes_dir first, as the "scene" axis, then --variant, then --grid) times
its seeds.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import pathlib
import string
from collections.abc import Sequence
from typing import Any

from jaxnerf import config as config_lib
from jaxnerf import config_flags
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, DataError
from jaxnerf.scenes import datasets as datasets_lib
from jaxnerf.scenes import scene_options
from jaxnerf.sweep.axes import Axis, Point, parse_grid, parse_seeds, parse_sets, parse_variants
from jaxnerf.sweep.base import (
    check_scene,
    read_base,
    resolve_data_dir,
    scene_candidates,
    scene_problem,
)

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
        # What training shows of itself (TensorBoard, validation renders).
        "tensorboard",
        "val_every",
        "val_factor",
        "coordinator_address",
        "num_processes",
        "process_id",
    }
)

HASH_LENGTH = 8
# Longer readable names are cut (the hash keeps them apart); file systems allow 255 bytes.
MAX_NAME_LENGTH = 150
_NAME_CHARS = frozenset(string.ascii_letters + string.digits + "._=,+-")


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
    """A validated sweep: its folder, scenes, axes and runs.

    data_dir: the scene folder (of a sweep over several scenes, the first).
    eval_max_images: test images each evaluation renders (0: all).
    description: what sweep.json and results.md record about how the sweep was made.
    scenes: the folders of the "scene" axis (the first axis) of a sweep over --scenes or
      --scenes_dir; () for a sweep of one --data_dir scene, which has no scene axis.
    skipped_scenes: (folder, why) of each --scenes or --scenes_dir folder left out.
    """

    sweep_dir: pathlib.Path
    data_dir: pathlib.Path
    axes: tuple[Axis, ...]
    runs: tuple[Run, ...]
    eval_max_images: int
    description: dict[str, Any]
    scenes: tuple[pathlib.Path, ...] = ()
    skipped_scenes: tuple[tuple[str, str], ...] = ()


def _check_sets_unswept(set_values: dict[str, Any], axes: Sequence[Axis]) -> None:
    """Raises ConfigError when a --set field is also swept by an axis."""
    swept = {name for axis in axes for point in axis.points for name, _ in point.overrides}
    for name in set_values:
        if name in swept:
            raise ConfigError(f"--set={name}=...: {name} is also swept; set it in one place.")


def _common_values(
    base_values: dict[str, Any],
    set_values: dict[str, Any],
    scene_dir: pathlib.Path | None,
    eval_max_images: int,
) -> dict[str, Any]:
    """The config values every run shares: the base, then --set, then the sweep's own.

    scene_dir: the one scene, or None when the scene axis sets each run's data_dir.
    """
    common = {**base_values, **set_values}
    common.pop("train_dir", None)
    common.pop("data_dir", None)
    if scene_dir is not None:
        common["data_dir"] = str(scene_dir)
    common.update(eval_at_end=True, eval_max_images=eval_max_images)
    return common


def _bounds_problem(path: pathlib.Path, datasets: set[str]) -> str | None:
    """Why a scene's near/far, where they are data (DeepVoxels), cannot be read."""
    for dataset in sorted(datasets):
        read_bounds = datasets_lib.bounds_reader_of(dataset)
        if read_bounds is None:
            continue
        try:
            read_bounds(str(path))
        except (ConfigError, DataError) as e:
            return str(e)
    return None


def _scene_axis(
    candidates: Sequence[pathlib.Path], datasets: set[str]
) -> tuple[Axis, list[tuple[str, str]]]:
    """The "scene" axis of the candidate folders that hold a scene of the runs' formats,
    and (folder, why) of the others. Raises ConfigError when none holds one."""
    kept: list[pathlib.Path] = []
    skipped: list[tuple[str, str]] = []
    for path in candidates:
        problem = scene_problem(path, datasets) or _bounds_problem(path, datasets)
        if problem:
            skipped.append((str(path), problem))
        else:
            kept.append(path)
    if not kept:
        reasons = "; ".join(f"{path}: {why}" for path, why in skipped)
        raise ConfigError(f"--scenes/--scenes_dir: no folder holds a scene ({reasons}).")
    points = tuple(
        Point(path.name, f"scene={path.name}", (("data_dir", str(path)),)) for path in kept
    )
    return Axis("scene", points, numeric=False), skipped


def _run_config(
    combo: tuple[Point, ...],
    seed: int,
    common: dict[str, Any],
    bounds_reader_of: scene_options.BoundsReaderOf,
) -> tuple[str, Config]:
    """One run's description and validated config, its train_dir not yet set.

    Its unset --near/--far are those jaxnerf.train picks (config_from_flags does the same
    with_default_bounds): NDC's 0 and 1, or the scene's own where bounds_reader_of gives
    its dataset a reader. run.flags then gives them, so the run trains with them and its
    config.json matches the plan.
    """
    values = dict(common)
    for point in combo:
        values.update(point.overrides)
    values["seed"] = seed
    description = ",".join([p.name_part for p in combo] + [f"seed={seed}"])
    try:
        config = config_flags.with_default_bounds(Config(**values), set(values), bounds_reader_of)
        config = config.validate()
    except (ConfigError, DataError) as e:
        raise ConfigError(f"Run {description}: {e}") from None
    return description, config


def _no_scene_yet(dataset: str) -> None:
    """No dataset's bounds are read: the runs planned before their scenes are checked (or,
    with several, known) keep the flags' --near/--far."""
    return None


def _plan_runs(
    axes: Sequence[Axis],
    seed_list: Sequence[int],
    common: dict[str, Any],
    root: pathlib.Path,
    bounds_reader_of: scene_options.BoundsReaderOf,
) -> list[Run]:
    """Every run, each point of the axes' product times each seed, in its folder in root.

    bounds_reader_of: as for config_flags.with_default_bounds (datasets_lib.bounds_reader_of),
      or _no_scene_yet before the scenes are checked.
    Raises ConfigError when two runs would have the same config (the same hash).
    """
    runs: list[Run] = []
    by_hash: dict[str, str] = {}
    for combo in itertools.product(*(axis.points for axis in axes)):
        for seed in seed_list:
            description, config = _run_config(combo, seed, common, bounds_reader_of)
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
    return runs


def _on_scenes(
    axes: list[Axis],
    runs: list[Run],
    seed_list: Sequence[int],
    common: dict[str, Any],
    root: pathlib.Path,
    scenes: list[pathlib.Path] | pathlib.Path,
) -> tuple[list[Axis], list[Run], list[pathlib.Path], list[tuple[str, str]]]:
    """The sweep's axes and runs on its scenes, the scene folders, and (folder, why) of
    the candidates skipped.

    runs: the runs planned without a scene axis or the scenes' bounds (_no_scene_yet),
      which tell the dataset formats.
    scenes: the one --data_dir scene (checked: ConfigError when it is none), or the
      candidate folders of --scenes/--scenes_dir, which become the first axis.
    """
    datasets = {run.config.dataset for run in runs}
    if isinstance(scenes, pathlib.Path):
        check_scene(scenes, datasets)
        # Now with the scene's bounds, where they are data.
        runs = _plan_runs(axes, seed_list, common, root, datasets_lib.bounds_reader_of)
        return axes, runs, [scenes], []
    scene_axis, skipped = _scene_axis(scenes, datasets)
    axes = [scene_axis, *axes]
    folders = [pathlib.Path(dict(p.overrides)["data_dir"]) for p in scene_axis.points]
    runs = _plan_runs(axes, seed_list, common, root, datasets_lib.bounds_reader_of)
    return axes, runs, folders, skipped


def prepare(
    sweep_dir: str | os.PathLike,
    base: str = "",
    grid: Sequence[str] = (),
    variants: Sequence[str] = (),
    sets: Sequence[str] = (),
    seeds: str = "",
    data_dir: str = "",
    eval_max_images: int = 0,
    scenes: str = "",
    scenes_dir: str = "",
) -> Plan:
    """Parses the sweep's flags into a Plan, validating every run's config.

    scenes, scenes_dir: several scenes (--scenes=DIR1,DIR2 and/or every scene folder in
      --scenes_dir), each its own runs; folders that hold no scene of the runs' dataset
      format are skipped (Plan.skipped_scenes). Instead of data_dir, the one scene.
    Raises ConfigError (naming the flag or the run) before anything is written.
    """
    if not str(sweep_dir):
        raise ConfigError(
            "--sweep_dir is required: the folder for the runs and results (runs/sweeps/x)."
        )
    if eval_max_images < 0:
        raise ConfigError(f"--eval_max_images must be >= 0 (0: all), got {eval_max_images}.")
    many = bool(scenes.strip() or scenes_dir)
    if many and data_dir:
        raise ConfigError(
            "--data_dir names one scene and --scenes/--scenes_dir several: give one or the other."
        )
    grid_axes = parse_grid(grid)
    variant_axis = parse_variants(variants, grid_axes)
    axes = ([variant_axis] if variant_axis else []) + grid_axes
    set_values = parse_sets(sets)
    seed_list = parse_seeds(seeds)
    base_values = read_base(base)
    candidates = scene_candidates(scenes, scenes_dir) if many else []
    data_dir = data_dir or ("" if many else base_values.get("data_dir", ""))
    if not base and not data_dir and not many:
        # As jaxnerf.train does: the built-in scene comes with the demo preset.
        base_values = dict(config_flags.demo_preset())
    scene_dir = None if many else resolve_data_dir(data_dir)
    _check_sets_unswept(set_values, axes)

    common = _common_values(base_values, set_values, scene_dir, eval_max_images)
    defaults = {f.name: f.default for f in config_lib.config_fields()}
    seed_list = seed_list if seed_list is not None else [common.get("seed", defaults["seed"])]
    root = pathlib.Path(sweep_dir).expanduser().resolve()

    # Every config is validated (on no scene yet, with several), which also tells which
    # dataset formats the scene folders must hold.
    runs = _plan_runs(axes, seed_list, common, root, _no_scene_yet)
    axes, runs, scene_dirs, skipped = _on_scenes(
        axes, runs, seed_list, common, root, candidates if many else scene_dir
    )
    record = {
        "base": base or ("(the demo preset)" if not (data_dir or many) else "(Config defaults)"),
        "sets": list(sets),
        "grid": list(grid),
        "variants": list(variants),
        "seeds": seed_list,
        "scene": ", ".join(path.name for path in scene_dirs),
        "eval_max_images": eval_max_images,
    }
    if many:
        record["scenes"] = [path.name for path in scene_dirs]
        record["skipped_scenes"] = [f"{path}: {why}" for path, why in skipped]
    return Plan(
        sweep_dir=root,
        data_dir=scene_dirs[0],
        axes=tuple(axes),
        runs=tuple(runs),
        eval_max_images=eval_max_images,
        description=record,
        scenes=tuple(scene_dirs) if many else (),
        skipped_scenes=tuple(skipped),
    )
