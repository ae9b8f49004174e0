"""What every run of a sweep shares: the --base flagfile's values, and its scene folders.

Reads the base flagfile, resolves --data_dir (or the built-in scene) to an absolute
folder, lists the folders of --scenes and --scenes_dir, and takes a quick look at each
so a wrong path fails (one scene) or is skipped (several) before any run.
"""

from __future__ import annotations

import os
import pathlib
from typing import Any

from jaxnerf import config_flags
from jaxnerf.errors import ConfigError

# Files each dataset format's scene folder holds, for a quick check before any run.
_SCENE_FILES = {
    "blender": ("transforms_train.json", "transforms_test.json"),
    "llff": ("poses_bounds.npy",),
    "deepvoxels": ("train/intrinsics.txt",),
}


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
        return config_flags.read_flagfile(path)
    except ValueError as e:
        raise ConfigError(f"--base={path}: bad value ({e}).") from None
    except ConfigError as e:
        raise ConfigError(f"--base: {e}") from None


def resolve_data_dir(data_dir: str) -> pathlib.Path:
    """The scene folder (absolute); '' is the built-in scene, generated once if missing."""
    if not data_dir:
        from jaxnerf.scenes import builtin

        return builtin.builtin_scene_dir().resolve()
    path = pathlib.Path(data_dir).expanduser().resolve()
    if not path.is_dir():
        raise ConfigError(f"--data_dir={data_dir}: no such folder.")
    return path


def scene_problem(data_dir: pathlib.Path, datasets: set[str]) -> str | None:
    """Why `data_dir` is no scene of the given dataset formats (None: it looks like one).

    Only a quick look, so a wrong folder is caught before the first run and not in each
    run's log; the readers (jaxnerf/*_reader.py) check everything else.
    """
    if not data_dir.is_dir():
        return "no such folder"
    for dataset in sorted(datasets):
        for name in _SCENE_FILES.get(dataset, ()):
            if not (data_dir / name).is_file():
                return f"no {name} there, which a {dataset!r} scene has"
    return None


def check_scene(data_dir: pathlib.Path, datasets: set[str]) -> None:
    """Raises ConfigError when the --data_dir folder lacks a file its dataset format needs."""
    problem = scene_problem(data_dir, datasets)
    if problem:
        raise ConfigError(
            f"--data_dir={data_dir}: {problem}; pass a scene folder (or no --data_dir for "
            "the built-in scene)."
        )


def scene_candidates(scenes: str, scenes_dir: str) -> list[pathlib.Path]:
    """The folders of --scenes (in order), then the subfolders of --scenes_dir (by name).

    Absolute paths, each once; whether each holds a scene is scene_problem's to say.
    Raises ConfigError for an empty --scenes entry, a missing --scenes_dir, or two
    scenes with one folder name (run names and hashes know a scene by its name).
    """
    paths: list[pathlib.Path] = []
    if scenes.strip():
        for part in scenes.split(","):
            if not part.strip():
                raise ConfigError(
                    f"--scenes={scenes}: empty entry; separate the folders by single commas."
                )
            paths.append(pathlib.Path(part.strip()).expanduser().resolve())
    if scenes_dir:
        parent = pathlib.Path(scenes_dir).expanduser().resolve()
        if not parent.is_dir():
            raise ConfigError(f"--scenes_dir={scenes_dir}: no such folder.")
        # Hidden folders (.git, .cache) are no scenes and not worth a word.
        subfolders = [p for p in parent.iterdir() if p.is_dir() and not p.name.startswith(".")]
        paths += sorted(p.resolve() for p in subfolders)
        if not any(p.parent == parent for p in paths):
            raise ConfigError(f"--scenes_dir={scenes_dir}: no subfolders, so no scenes.")
    unique = list(dict.fromkeys(paths))
    by_name: dict[str, pathlib.Path] = {}
    for path in unique:
        if path.name in by_name:
            raise ConfigError(
                f"Two scenes are named {path.name!r} ({by_name[path.name]} and {path}): runs "
                "know a scene by its folder name; sweep them separately."
            )
        by_name[path.name] = path
    return unique
