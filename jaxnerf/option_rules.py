"""The rules a Config field states where it is declared: option() declares a field of
a layer's options class (scenes/scene_options.py and the others, which jaxnerf/config.py
composes into the one Config)."""

from __future__ import annotations

import dataclasses
from typing import Any

# The values of option's resume rule.
RESUME_RULES = ("refused", "safe")


def option(
    default: Any,
    help_text: str,
    *,
    resume: str = "refused",
    compiled: bool = True,
    train_step_only: bool = False,
    compared_on_resume: bool = True,
    minimum: int | None = None,
) -> Any:
    """A Config field: its default, its flag's help text and the rules that hold for it.

    The defaults are the common case, a setting of what is trained; the field sets of
    jaxnerf/config.py (SAFE_TO_CHANGE_ON_RESUME and the others) are read off these, so a
    new field states its rules where it is declared.
    resume: 'safe' where a resumed run may change it with --allow_config_change (where
      files are, how long to train, how often to log or save, the fault guards); else
      'refused'.
    compiled: False where jitted code never reads it: for_compile() resets it, so that
      changing it compiles nothing anew.
    train_step_only: only the train step reads it (how it draws, schedules and budgets):
      for_rendering() resets it, so that runs differing only in such fields share their
      compiled render and initialisation programs.
    compared_on_resume: False where resuming does not compare the saved value at all
      (the run folder itself, permissions and process flags of one command, the viewer).
    minimum: the least value validate() accepts (1: a count or size that must be
      positive, 0: one that may be zero); None where no such bound holds.
    """
    rules = {
        "help": help_text,
        "resume": resume,
        "compiled": compiled,
        "train_step_only": train_step_only,
        "compared_on_resume": compared_on_resume,
        "minimum": minimum,
    }
    return dataclasses.field(default=default, metadata=rules)
