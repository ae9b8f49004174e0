"""A run's options: its folder, its intervals and guards, its evaluation, and what it
shows of itself while it trains (progress, TensorBoard, validation renders).

A part of the one Config (jaxnerf/config.py composes it): the fields the run's
management reads; most may change when a run resumes.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.option_rules import option


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """The run's management and monitoring fields of Config."""

    # Not compared on resume: the saved config is the one found in train_dir, wherever
    # the folder now is.
    train_dir: str = option(
        "",
        "Run folder for checkpoints, logs and config. Empty: a fresh one.",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    print_every: int = option(
        100,
        "Steps between progress lines and metrics.jsonl rows.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    checkpoint_every: int = option(
        5000,
        "Steps between checkpoints.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    keep_checkpoints: int = option(
        3,
        "Newest checkpoints kept on disk.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    max_nonfinite_steps: int = option(
        10,
        "Consecutive skipped steps with a non-finite loss before training stops.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    blank_check_steps: int = option(
        2000,
        "Early steps watched for a blank render (opacity ~0 or ~1 on every ray; 0: off).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    blank_patience: int = option(
        100,
        "Blank steps in a row that count as a collapse.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    blank_restarts: int = option(
        0,
        "On a collapse, restart from step 0 with the next seed, at most this often (0: warn).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    # Not compared on resume: a permission of one command.
    allow_config_change: bool = option(
        False,
        "Resume although safe fields (max_steps, intervals, data_dir...) changed.",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    chunk: int = option(
        0,
        "Rays per rendering chunk at evaluation (0: chosen from the free memory).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    eval_at_end: bool = option(
        False, "Evaluate on the test split when training ends.", resume="safe", compiled=False
    )
    eval_max_images: int = option(
        0,
        "Test images evaluated by eval_at_end (0: all).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    # Looking at training (docs/looking.md, "TensorBoard and validation renders"): what training
    # shows of itself, not what it trains. The viewer is not even compared on resume: it
    # is what this command shows of the run.
    tensorboard: bool = option(
        False,
        "Also write TensorBoard event files to train_dir/tensorboard/ (the progress rows, "
        "validation renders and eval_at_end's means), with tensorboardX: pip install -e "
        "'.[tensorboard]'.",
        resume="safe",
        compiled=False,
    )
    val_every: int = option(
        0,
        "Steps between renders of the validation view (the first val image, at 1/val_factor "
        "of the training size) to train_dir/val/step_XXXXXX.png (truth | render | depth) "
        "with a val_psnr row in metrics.jsonl (0: none).",
        resume="safe",
        compiled=False,
    )
    val_factor: int = option(
        2,
        "The validation view is rendered this many times smaller than the training images.",
        resume="safe",
        compiled=False,
    )

    def check_run(self) -> None:
        if self.val_every < 0:
            raise ConfigError(
                f"--val_every must be >= 0 (0: no validation renders), got {self.val_every}."
            )
        if self.val_factor <= 0:
            raise ConfigError(f"--val_factor must be a positive integer, got {self.val_factor}.")
