"""Trains NeRF on a scene.

    python -m jaxnerf.train                       # built-in scene, demo preset
    python -m jaxnerf.train --flagfile=experiments/blender_cpu.flags \\
        --data_dir=../shared/data/nerf_synthetic/lego --train_dir=runs/lego_cpu

A train_dir that already holds checkpoints is resumed from the newest one; since the
randomness of step k depends only on (seed, k), the resumed run equals an
uninterrupted one. Progress goes to stdout and train_dir/metrics.jsonl.

Every device is used, the batch split along rays (jaxnerf/parallel.py);
--coordinator_address, --num_processes and --process_id join several processes
(hosts) into one run, in which process 0 alone prints and writes logs.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import pathlib
import signal
import sys
import time

import jax
from absl import app, flags, logging

from jaxnerf import checkpoints, parallel, scene, training
from jaxnerf import config as config_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, TrainingError, run_main


def resolve_config() -> Config:
    """The run's config: flags, the demo preset without --data_dir, a fresh train_dir."""
    preset = None if flags.FLAGS.data_dir else config_lib.DEMO_PRESET
    config = config_lib.config_from_flags(preset)
    parallel.initialize(config)
    parallel.quiet_unless_main_process()
    if jax.process_count() > 1 and not config.train_dir:
        raise ConfigError(
            "--train_dir is required with several processes: they share one run folder "
            "(on a file system every host sees), and each would otherwise pick its own."
        )
    if not config.data_dir:
        data_dir = scene.builtin_scene_dir()
        print(f"No --data_dir: using the built-in scene at {data_dir} with the demo preset.")
        config = dataclasses.replace(config, data_dir=str(data_dir))
    if not config.train_dir:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        name = pathlib.Path(config.data_dir).name
        config = dataclasses.replace(
            config, train_dir=str(pathlib.Path("runs") / f"{name}-{stamp}")
        )
        print(f"No --train_dir: writing this run to {config.train_dir}")
    return config


def check_resume_config(config: Config, saved_path: pathlib.Path) -> None:
    """Refuses to resume a run whose saved config differs in a field that matters."""
    saved = Config.load(saved_path)
    differing = [
        f"{f.name} (saved {getattr(saved, f.name)!r}, now {getattr(config, f.name)!r})"
        for f in dataclasses.fields(Config)
        if f.name not in config_lib.SAFE_TO_CHANGE_ON_RESUME
        and getattr(saved, f.name) != getattr(config, f.name)
    ]
    if differing:
        raise ConfigError(
            f"{saved_path.parent} was trained with a different config: {'; '.join(differing)}. "
            "Use the same flags to resume, or pick a new --train_dir."
        )


class _StopRequest:
    """Turns SIGINT/SIGTERM into a request honoured between steps (then a checkpoint)."""

    def __init__(self):
        self.signal_name = None
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.signal_name is not None:  # A second signal: stop now.
            raise KeyboardInterrupt
        self.signal_name = signal.Signals(signum).name


def train(config: Config, until_step: int | None = None) -> training.TrainState:
    """Runs (or resumes) training to config.max_steps; returns the final state.

    until_step: stop (with a checkpoint) after this step instead, as a kill would;
      the schedule still runs to max_steps.
    """
    train_dir = pathlib.Path(config.train_dir)
    try:
        train_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"Cannot create --train_dir {train_dir} ({e}).") from None
    # The batch is split over every device of every process (one code path for one);
    # refused before config.json is written, so the fixed command is no "changed config".
    mesh = parallel.device_mesh()
    parallel.check_divides("batch_size", config.batch_size, mesh)
    config_path = train_dir / "config.json"
    if config_path.exists():
        check_resume_config(config, config_path)
    if parallel.is_main_process():
        config.save(config_path)

    all_rays, all_pixels, layout, split = parallel.load_train_rays(config, mesh)
    print(
        f"Training on {layout.num_rays // layout.rays_per_image} images of {split.width}x"
        f"{split.height} ({layout.num_rays} rays) from {config.data_dir} on "
        f"{parallel.describe(mesh)}, {config.batch_size // mesh.size} rays per device and step"
    )

    checkpointer = checkpoints.Checkpointer(train_dir, config.keep_checkpoints)
    state = parallel.replicate(training.init_state(config), mesh)
    if checkpointer.latest_step() is not None:
        state = checkpointer.restore(state)
        print(f"Resumed from {checkpointer.directory}/{int(state.step)}")
    step = int(state.step)
    last_step = config.max_steps if until_step is None else min(until_step, config.max_steps)
    compile_config = config.for_compile()
    stop = _StopRequest()
    log_path = train_dir / "metrics.jsonl"
    window_start, window_steps, first_step = time.perf_counter(), 0, True
    nonfinite_in_a_row = 0
    try:
        while step < last_step:
            if parallel.any_process(stop.signal_name is not None):
                checkpointer.save(state)
                reason = stop.signal_name or "A stop signal to another process"
                print(
                    f"{reason}: saved step {step} to {checkpointer.directory}. "
                    f"Resume with the same command (--train_dir={train_dir})."
                )
                sys.exit(130)
            state, stats = training.train_step(state, all_rays, all_pixels, compile_config, layout)
            step += 1
            if not bool(stats["finite"]):
                nonfinite_in_a_row += 1
                print(f"step {step}: non-finite loss {float(stats['loss'])}; step skipped.")
                if nonfinite_in_a_row >= config.max_nonfinite_steps:
                    raise TrainingError(
                        f"The loss was non-finite for {nonfinite_in_a_row} steps in a row (up to "
                        f"step {step}); training stopped. The last good checkpoint is step "
                        f"{checkpointer.latest_step()} in {checkpointer.directory}. Try a lower "
                        "--lr_init or more --lr_warmup_steps, and check the images for NaNs."
                    )
            else:
                nonfinite_in_a_row = 0
            if first_step:
                # Compilation is timed apart, so rays/s measures steady-state steps.
                print(
                    f"Compiled and ran the first step in {time.perf_counter() - window_start:.1f} s"
                )
                first_step, window_start = False, time.perf_counter()
            else:
                window_steps += 1
            if step % config.print_every == 0 or step == last_step:
                elapsed = time.perf_counter() - window_start
                steps_per_sec = window_steps / elapsed if window_steps else float("nan")
                row = {k: float(v) for k, v in stats.items()}
                row.update(step=step, rays_per_sec=steps_per_sec * config.batch_size)
                if parallel.is_main_process():
                    with open(log_path, "a") as f:
                        f.write(json.dumps(row) + "\n")
                eta = "?"
                if math.isfinite(steps_per_sec):
                    eta = datetime.timedelta(seconds=int((last_step - step) / steps_per_sec))
                print(
                    f"step {step}/{config.max_steps}  loss {row['loss']:.5f}  "
                    f"psnr {row['psnr']:.2f}  lr {row['lr']:.2e}  "
                    f"{row['rays_per_sec']:.0f} rays/s  eta {eta}",
                    flush=True,
                )
                window_start, window_steps = time.perf_counter(), 0
            if step % config.checkpoint_every == 0 or step == last_step:
                checkpointer.save(state)
    finally:
        checkpointer.close()
    return state


def define_flags() -> None:
    config_lib.define_flags()


def quiet_library_logs() -> None:
    """Orbax logs every checkpoint step at INFO; keep stdout for progress lines."""
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        raise ConfigError(f"Unexpected arguments {argv[1:]}; flags look like --name=value.")
    quiet_library_logs()
    config = resolve_config()
    state = train(config)
    if config.eval_at_end:
        from jaxnerf import eval as eval_lib

        eval_lib.evaluate(
            config, state.params, int(state.step), "test", None, config.eval_max_images
        )


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
