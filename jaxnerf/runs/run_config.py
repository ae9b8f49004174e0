"""A run folder's config.json: which changes a resumed run accepts, and its writing."""

from __future__ import annotations

import dataclasses
import os
import pathlib

from jaxnerf import config as config_lib
from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.runs import attempt_fence


def _resolved(path: str) -> str:
    return os.path.realpath(os.path.expanduser(path)) if path else path


def config_changes(saved: Config, config: Config) -> list[str]:
    """The names of the fields in which `config` differs from a run's saved config.

    The fields of config_lib.NOT_COMPARED_ON_RESUME are left out (the run folder, a
    permission of one command, the process and viewer flags: the options modules say
    why at each); data_dir counts as changed only when it resolves to another folder.
    """
    changed = []
    for field in dataclasses.fields(Config):
        name = field.name
        if name in config_lib.NOT_COMPARED_ON_RESUME:
            continue
        old, new = getattr(saved, name), getattr(config, name)
        if name == "data_dir":
            old, new = _resolved(old), _resolved(new)
        if old != new:
            changed.append(name)
    return changed


def check_resume_config(config: Config, saved_path: pathlib.Path) -> list[str]:
    """Refuses to resume a run whose saved config differs, unless allowed; the changes.

    Changes of fields outside SAFE_TO_CHANGE_ON_RESUME are always refused, safe ones
    unless --allow_config_change is given. Returns the names of the accepted changes.
    """
    saved = Config.load(saved_path)
    changed = config_changes(saved, config)

    def describe(names: list[str]) -> str:
        return "; ".join(
            f"{n} (saved {getattr(saved, n)!r}, now {getattr(config, n)!r})" for n in names
        )

    safe = config_lib.SAFE_TO_CHANGE_ON_RESUME
    if saved.sampler_kind.grouping_changes_training:
        safe = safe - {"group_rays"}
    unsafe = [n for n in changed if n not in safe]
    if unsafe:
        raise ConfigError(
            f"{saved_path.parent} was trained with a different config: {describe(unsafe)}. "
            f"These change what is trained: resume with the saved values ({saved_path}), "
            "or pick a new --train_dir."
        )
    if changed and not config.allow_config_change:
        raise ConfigError(
            f"{saved_path.parent} was trained with other values of {describe(changed)}. "
            "Pass --allow_config_change to resume with the new values, or use the saved "
            f"ones ({saved_path})."
        )
    return changed


def prepare_train_dir(config: Config) -> None:
    """Creates train_dir (or checks a resumed run's config) and saves config.json."""
    train_dir = pathlib.Path(config.train_dir)
    try:
        train_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"Cannot create --train_dir {train_dir} ({e}).") from None
    config_path = train_dir / "config.json"
    if config_path.exists():
        changed = check_resume_config(config, config_path)
        if changed:
            print(f"Resuming {train_dir} with new values of {', '.join(changed)}.")
    if not devices.is_main_process():
        return
    try:
        # The permission to change fields belongs to this command, not to the run, and
        # so does the viewer beside it.
        attempt_fence.check(str(config_path))
        command_only = dict(allow_config_change=False, viewer=False, viewer_port=Config.viewer_port)
        dataclasses.replace(config, **command_only).save(config_path)
    except OSError as e:
        raise ConfigError(
            f"Cannot write to --train_dir {train_dir} ({e}); pick a folder you can write to."
        ) from None
