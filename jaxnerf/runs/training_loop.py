"""The training loop: steps from the newest intact checkpoint on, with the guards,
checkpoints, validation renders and logs a run carries from step to step."""

from __future__ import annotations

import dataclasses
import datetime
import functools
import os
import pathlib
import time
from collections.abc import Callable

import jax

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.nerf.rays import Rays
from jaxnerf.runs import attempt_fence, guards, tensorboard_log, validation_view
from jaxnerf.runs.progress_log import MetricsLog, Progress
from jaxnerf.runs.stop_request import StopRequest
from jaxnerf.training import ray_store, train_step


@dataclasses.dataclass(frozen=True)
class TrainingRays:
    """The rays a run trains on (ray_store.load_train_rays): Rays [slots, 3] each and
    pixels [slots, 3 or 4], split along rays over the mesh; their layout; and with
    --precrop_steps the global indices of the images' central rays (None without)."""

    rays: Rays
    pixels: jax.Array
    layout: ray_store.RayLayout
    central: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Monitors:
    """What shows a run as it trains: its TensorBoard log, its validation view (None
    without --val_every), and on_step, None or called with (step, state) after each
    step (the live viewer's Viewer.offer; cheap unless a browser is watching)."""

    board: tensorboard_log.TensorBoardLog
    val_view: validation_view.ValidationView | None = None
    on_step: Callable[[int, train_step.TrainState], None] | None = None


class TrainingRun:
    """What the training loop carries from step to step besides the train state: the
    checkpointer, the metrics log, the stop request and the guards' counters, and what
    shows the run (Monitors)."""

    def __init__(self, config: Config, checkpointer, stop: StopRequest, layout,
                 monitors: Monitors, empty_background=None):  # fmt: skip
        self.config, self.checkpointer, self.stop, self.layout = config, checkpointer, stop, layout
        self.train_dir = pathlib.Path(config.train_dir)
        self.log = MetricsLog(self.train_dir / "metrics.jsonl", enabled=devices.is_main_process())
        self.board, self.val_view = monitors.board, monitors.val_view
        self.nonfinite = guards.NonfiniteGuard(config.max_nonfinite_steps)
        # Moving the run's folders aside on a restart is left to single-process runs.
        self.blank = guards.BlankGuard(
            config, can_restart=jax.process_count() == 1, empty_background=empty_background
        )
        self.blank_what = ""  # The newest blank render, described.

    def restore(self) -> train_step.TrainState:
        """The newest intact checkpoint's state and counters (a fresh state without one)."""
        initial = devices.replicate(train_step.init_state(self.config), self.layout.mesh)
        restored = self.checkpointer.restore_newest(initial)
        state, info = (initial, {}) if restored is None else restored
        if restored is not None:
            print(f"Resumed from {self.checkpointer.step_path(int(state.step))}")
        # A blank-render restart trains with seed + restarts; its checkpoints record it.
        self.blank.restore(info)
        self.nonfinite.restore(info)
        if self.blank.restarts:
            print(
                f"This run restarted {self.blank.restarts} time(s) after a blank render: "
                f"seed {self.blank.seed}."
            )
        self.stop.made(int(state.step))
        self.stop.saved(self.checkpointer.latest_step())
        self.log.drop_after(int(state.step))
        self.board.start(after_step=int(state.step))
        return state

    def save(self, state: train_step.TrainState) -> None:
        # The guards' counters travel with the state, so a resumed run stops, warns and
        # restarts exactly where an uninterrupted one would.
        counters = {**self.blank.counters(), **self.nonfinite.counters()}
        with self.stop.busy():
            self.checkpointer.save(state, counters)
        self.stop.saved(int(state.step))

    def validate(self, state: train_step.TrainState, step: int) -> float:
        """Renders the validation view: its PNG, a val_psnr row, TensorBoard's val/psnr
        and image. Returns the seconds it took."""
        start = time.perf_counter()
        image, psnr = validation_view.render_validation(
            self.val_view, state.model, self.config, self.layout.mesh
        )
        path = validation_view.panel_path(self.train_dir, step)
        if devices.is_main_process():
            validation_view.write_panel(path, image)
        self.log.append({"step": step, "val_psnr": psnr})
        self.board.scalars(step, {"psnr": psnr}, "val")
        self.board.image(step, "val/truth_render_depth", image)
        seconds = time.perf_counter() - start
        print(f"step {step}: validation view psnr {psnr:.2f} ({seconds:.1f} s) -> {path}")
        return seconds

    def check_step(self, step: int, stats: dict) -> guards.Verdict:
        """Runs the guards on a step's stats: logs, warns, raises; the blank verdict."""
        finite = bool(stats["finite"])
        skipped = self.nonfinite.observe(step, finite, float(stats["loss"]))
        if skipped is not None:
            print(
                f"step {step}: non-finite loss {skipped['loss']}; step skipped "
                f"({skipped['in_a_row']} in a row)."
            )
            self.log.append(skipped)
            self.nonfinite.check(step, self.checkpointer.latest_step(), self.checkpointer.directory)
        acc_min, acc_max = float(stats["acc_min"]), float(stats["acc_max"])
        verdict = self.blank.observe(step, finite, acc_min, acc_max)
        if verdict is guards.Verdict.GO_ON:
            return verdict
        self.blank_what = (
            f"the render has been blank (opacity between {acc_min:.3f} and {acc_max:.3f} on "
            f"every ray of the batch) for {self.blank.in_a_row} steps in a row, up to step {step}"
        )
        self.log.append({"step": step, "event": "blank_render", "seed": self.blank.seed})
        if verdict is guards.Verdict.WARN:
            print(
                f"Warning: {self.blank_what}, the known white/black-image failure. Training "
                "goes on; --blank_restarts=1 restarts from scratch with the next seed when "
                "this happens, and --precrop_steps=500 (the image centres first, as "
                "nerf-pytorch's Blender configs train) helps avoid it.",
                flush=True,
            )
        return verdict

    def restart(self) -> train_step.TrainState:
        """Sets the blank attempt aside and starts over from step 0 with the next seed."""
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        aside = self.train_dir / f"blank_seed{self.blank.seed}-{stamp}"
        with self.stop.busy():
            self.checkpointer.move_all(aside / "checkpoints")
            self.log.move_to(aside / "metrics.jsonl")
            self.board.move_to(aside / tensorboard_log.FOLDER)
            renders = self.train_dir / validation_view.FOLDER
            if devices.is_main_process() and renders.is_dir():
                attempt_fence.check(f"the move of {renders}")
                os.replace(renders, aside / validation_view.FOLDER)
        self.board.start(after_step=0)
        self.blank.restart()
        self.nonfinite.in_a_row = 0
        seed = self.blank.seed
        print(
            f"With seed {seed - 1}, {self.blank_what}. Restarting from step 0 with seed "
            f"{seed} (restart {self.blank.restarts} of at most {self.config.blank_restarts}); "
            f"the abandoned attempt is in {aside}. To repeat this run directly, train with "
            f"--seed={seed}.",
            flush=True,
        )
        initial = train_step.init_state(self.blank.attempt_config)
        state = devices.replicate(initial, self.layout.mesh)
        self.stop.made(0)
        self.save(state)  # From here a kill resumes the new attempt.
        self.log.append({"step": 0, "event": "blank_restart", "seed": seed})
        return state


def loop(
    config: Config,
    training: TrainingRays,
    checkpointer,
    stop: StopRequest,
    monitors: Monitors,
    until_step: int | None = None,
    empty_background: bool | None = None,
) -> train_step.TrainState:
    """The training loop of train(), from the newest intact checkpoint on, to
    config.max_steps or until_step if sooner.

    empty_background: whether the training images show empty space around the scene
      (guards.background_is_empty; None: the dataset's usual).
    """
    layout = training.layout
    run = TrainingRun(config, checkpointer, stop, layout, monitors, empty_background)
    state = run.restore()
    step = int(state.step)
    last_step = config.max_steps if until_step is None else min(until_step, config.max_steps)
    compile_config = run.blank.attempt_config.for_compile()
    progress = Progress(config, last_step, run.log, run.board)
    while step < last_step:
        honour_stop_request(stop, run, state)
        subset = training.central if step < config.precrop_steps else None
        state, stats = train_step.train_step(
            state, training.rays, training.pixels, compile_config, layout, subset
        )
        stats = jax.device_get(stats)
        step += 1
        stop.made(step)
        if run.check_step(step, stats) is guards.Verdict.RESTART:
            state, step = run.restart(), 0
            compile_config = run.blank.attempt_config.for_compile()
            progress.restart()
            continue
        progress.step_done(step, stats)
        if monitors.on_step is not None:
            monitors.on_step(step, state)
        if config.val_every and step % config.val_every == 0:
            progress.leave_out(run.validate(state, step))
        if step % config.checkpoint_every == 0 or step == last_step:
            run.save(state)
    # A signal during the last step is honoured too (the state is saved by now), so
    # that --eval_at_end does not start an evaluation after a stop request.
    honour_stop_request(stop, run, state)
    return state


def honour_stop_request(stop: StopRequest, run: TrainingRun, state: train_step.TrainState) -> None:
    """Saves state and exits with 130 if any process was asked to stop (collective)."""
    if devices.any_process(stop.signal_name is not None):
        stop.signal_name = stop.signal_name or "A stop signal to another process"
        stop.exit(functools.partial(run.save, state))
