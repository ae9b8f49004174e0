"""A training run's progress: train_dir/metrics.jsonl and the step lines on stdout."""

from __future__ import annotations

import datetime
import json
import math
import os
import pathlib
import time

from jaxnerf.config import Config
from jaxnerf.errors import TrainingError
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.runs import attempt_fence, tensorboard_log


class MetricsLog:
    """train_dir/metrics.jsonl: one JSON object per line, each with its "step"."""

    def __init__(self, path: pathlib.Path, enabled: bool = True):
        self.path = path
        self.enabled = enabled  # Only process 0 of a multi-process run writes.

    def append(self, row: dict) -> None:
        if not self.enabled:
            return
        attempt_fence.check(f"a row of {self.path.name}")
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps(row) + "\n")
        except OSError as e:
            raise TrainingError(
                f"Cannot write {self.path} ({e}). Free some disk space and run the same "
                "command again to resume from the newest checkpoint."
            ) from None

    def drop_after(self, step: int) -> None:
        """Drops the rows after `step` (a killed run's, to be logged again on resuming)
        and lines cut short by a kill, so the log reads as one uninterrupted run's."""
        if not self.enabled or not self.path.exists():
            return
        lines = self.path.read_text().splitlines()
        kept = []
        for line in lines:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= step:
                kept.append(line)
        if kept == lines:
            return
        attempt_fence.check(f"the rewrite of {self.path.name}")
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)
        except OSError as e:
            raise TrainingError(
                f"Cannot rewrite {self.path} ({e}). Free some disk space and run the same "
                "command again."
            ) from None

    def move_to(self, destination: pathlib.Path) -> None:
        if self.enabled and self.path.exists():
            attempt_fence.check(f"the move of {self.path.name}")
            destination.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self.path, destination)


class Progress:
    """Progress lines and metrics rows every --print_every steps and at the last step.

    rays/s counts steady-state steps only: the first step of an attempt, with its
    compilation, is timed apart, and so are validation renders; attempt_seconds is
    the attempt's training time so far (compilation in, validation renders out). The rows also go to
    TensorBoard (board), as train/<name>.
    """

    def __init__(
        self,
        config: Config,
        last_step: int,
        log: MetricsLog,
        board: tensorboard_log.TensorBoardLog | None = None,
    ):
        self.config, self.last_step, self.log, self.board = config, last_step, log, board
        self.sampler = sampler_for(config)
        self.restart()

    def restart(self) -> None:
        """A new attempt: its first step compiles again."""
        self.window_start, self.window_steps, self.first_step = time.perf_counter(), 0, True
        self.attempt_start = self.window_start

    def step_done(self, step: int, stats: dict) -> None:
        if self.first_step:
            elapsed = time.perf_counter() - self.window_start
            print(f"Compiled and ran the first step in {elapsed:.1f} s")
            self.first_step, self.window_start = False, time.perf_counter()
        else:
            self.window_steps += 1
        if step % self.config.print_every == 0 or step == self.last_step:
            self._report(step, stats)

    def leave_out(self, seconds: float) -> None:
        """Time spent beside training (a validation render), kept out of rays/s."""
        self.window_start += seconds
        self.attempt_start += seconds

    def _report(self, step: int, stats: dict) -> None:
        elapsed = time.perf_counter() - self.window_start
        steps_per_sec = self.window_steps / elapsed if self.window_steps else float("nan")
        row = {k: float(v) for k, v in stats.items()}
        row.update(step=step, rays_per_sec=steps_per_sec * self.config.batch_size)
        # Training time of this attempt (its compilation in, validation renders out):
        # PSNR against time for the runs that never stopped.
        row["attempt_seconds"] = time.perf_counter() - self.attempt_start
        self.log.append(row)
        if self.board is not None:
            self.board.scalars(step, {k: v for k, v in row.items() if k != "step"}, "train")
        eta = "?"
        if math.isfinite(steps_per_sec):
            eta = datetime.timedelta(seconds=int((self.last_step - step) / steps_per_sec))
        # The statistics the sampler declares (the occupancy sampler's work, the
        # proposal sampler's losses).
        declared = "".join(
            f"  {s.shown.format(row[s.name])}" for s in self.sampler.statistics if s.name in row
        )
        print(
            f"step {step}/{self.config.max_steps}  loss {row['loss']:.5f}  "
            f"psnr {row['psnr']:.2f}  lr {row['lr']:.2e}  "
            f"{row['rays_per_sec']:.0f} rays/s{declared}  eta {eta}",
            flush=True,
        )
        self.window_start, self.window_steps = time.perf_counter(), 0
