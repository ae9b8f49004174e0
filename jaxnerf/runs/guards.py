"""The training loop's guards against the two known ways a run goes wrong.

`NonfiniteGuard` counts non-finite steps in a row (train_step skips their update) and
says when to give up; `BlankGuard` watches for the white/black-image failure of the
first steps and says when to warn or to restart with the next seed. Each keeps the
counters it needs across steps and hands them to every checkpoint (`counters`), so a
resumed run stops, warns and restarts exactly where an uninterrupted one would. They
decide; the training loop (jaxnerf/train.py) prints, logs and acts.
"""

from __future__ import annotations

import dataclasses
import enum

from jaxnerf.config import Config
from jaxnerf.errors import TrainingError

# Opacity within which every ray of a batch counts as transparent (or opaque).
BLANK_TOLERANCE = 0.01


@dataclasses.dataclass
class NonfiniteGuard:
    """Skipped steps with a non-finite loss: `max_in_a_row` of them in a row end the run."""

    max_in_a_row: int
    in_a_row: int = 0

    def observe(self, step: int, finite: bool, loss: float) -> dict | None:
        """Counts a step; the metrics row of a skipped one (None for a finite step)."""
        if finite:
            self.in_a_row = 0
            return None
        self.in_a_row += 1
        return {
            "step": step,
            "event": "nonfinite_step_skipped",
            "loss": loss,
            "in_a_row": self.in_a_row,
        }

    def check(self, step: int, last_good_step: int | None, directory: str) -> None:
        """Raises TrainingError once the steps in a row reach the limit."""
        if self.in_a_row < self.max_in_a_row:
            return
        raise TrainingError(
            f"The loss was non-finite for {self.in_a_row} steps in a row (up to step "
            f"{step}); training stopped. The last good checkpoint is step {last_good_step} "
            f"in {directory}. Try a lower --lr_init or more --lr_warmup_steps, and check the "
            "images for NaNs."
        )

    def counters(self) -> dict:
        return {"nonfinite_in_a_row": self.in_a_row}

    def restore(self, counters: dict) -> None:
        """Takes back the counters a checkpoint saved (none: a fresh run's)."""
        self.in_a_row = int(counters.get("nonfinite_in_a_row", 0))


def background_is_empty(config: Config, split) -> bool:
    """Whether a scene's training images show empty space around it, so that a render
    opaque on every ray is a failure: DeepVoxels' renders, and Blender-layout scenes
    whose files carry alpha (nerf_synthetic's RGBA). A Blender-layout scene of RGB
    photos (e.g. a capture of jaxnerf.capture) fills every pixel, as LLFF's do.

    split: the training SceneSplit (its `channels`: 4 for RGBA files, 3 for RGB).
    """
    if config.dataset == "deepvoxels":
        return True
    return config.dataset == "blender" and split.channels != 3


def is_blank(acc_min: float, acc_max: float, config: Config, empty_background=None) -> bool:
    """Whether a batch's render is blank: every ray nearly transparent, or (where the
    background is empty space) every ray nearly opaque.

    acc_min, acc_max: the least and greatest opacity over the batch (train_step stats).
    empty_background: background_is_empty's answer; None: the dataset's usual (Blender
    and DeepVoxels scenes have one, LLFF's do not).
    """
    if empty_background is None:
        empty_background = config.dataset in ("blender", "deepvoxels")
    transparent = acc_max < BLANK_TOLERANCE
    opaque = empty_background and acc_min > 1.0 - BLANK_TOLERANCE
    return bool(transparent or opaque)


class Verdict(enum.Enum):
    """What the loop does about a blank render."""

    GO_ON = "go_on"
    WARN = "warn"  # Blank for `patience` steps, and no restart left (or allowed).
    RESTART = "restart"  # Blank for `patience` steps: start over with the next seed.


@dataclasses.dataclass
class BlankGuard:
    """The white/black-image failure: a render blank on every ray of the batch for
    `patience` steps in a row within the first `check_steps` steps.

    (--blank_check_steps, --blank_patience). The run then restarts from step 0 with seed
    config.seed + restarts, at most --blank_restarts times and only where `can_restart`
    (single-process runs: moving the run's folders aside is left to them), and
    otherwise warns once.
    """

    config: Config  # Its seed is the first attempt's.
    can_restart: bool = True
    empty_background: bool | None = None  # is_blank's; None: the dataset's usual.
    restarts: int = 0
    in_a_row: int = 0

    @property
    def seed(self) -> int:
        """The seed of the current attempt."""
        return self.config.seed + self.restarts

    @property
    def attempt_config(self) -> Config:
        """The run's config with the current attempt's seed."""
        return dataclasses.replace(self.config, seed=self.seed)

    def observe(self, step: int, finite: bool, acc_min: float, acc_max: float) -> Verdict:
        """Counts a step of the current attempt; what to do about it."""
        if not finite or step > self.config.blank_check_steps:
            return Verdict.GO_ON
        blank = is_blank(acc_min, acc_max, self.config, self.empty_background)
        self.in_a_row = self.in_a_row + 1 if blank else 0
        if self.in_a_row != self.config.blank_patience:
            return Verdict.GO_ON
        if self.can_restart and self.restarts < self.config.blank_restarts:
            return Verdict.RESTART
        return Verdict.WARN

    def restart(self) -> None:
        """Starts the next attempt (its seed is the next one)."""
        self.restarts += 1
        self.in_a_row = 0

    def counters(self) -> dict:
        return {
            "seed": self.seed,
            "blank_restarts": self.restarts,
            "blank_in_a_row": self.in_a_row,
        }

    def restore(self, counters: dict) -> None:
        """Takes back the counters a checkpoint saved (none: a fresh run's)."""
        self.restarts = int(counters.get("blank_restarts", 0))
        self.in_a_row = int(counters.get("blank_in_a_row", 0))
