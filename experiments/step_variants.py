"""Seconds per train step of flag variants, on one trained run, in one process.

    python -m experiments.step_variants --run=runs/lego_occupancy \\
        --variant=grid_update_cells=524288 --variant=grid_update_cells=131072 \\
        --variant=batch_size=1024 [--steps=48] [--repeats=2]

Each variant is the run's saved config with the listed fields changed (integers,
floats or booleans as the field holds them); every variant starts from the run's
newest checkpoint (a trained state: how much of the box its grid skips decides the
step's cost), compiles its step, and then the variants take turns, `repeats` rounds
of `steps` steps each. A round's mean includes its grid updates, which is why it is
the mean and not the median. Prints one line per variant with the mean of every
round and the rays per second. Ratios in one run are what to compare: this machine's
speed drifts.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np
from absl import app, flags

from jaxnerf import devices, errors
from jaxnerf.config import Config
from jaxnerf.runs import run_folder
from jaxnerf.training import ray_store, train_step


def define_flags() -> None:
    """The flags, defined only when run as a script (tests import the module)."""
    flags.DEFINE_string("run", None, "A trained run's folder (its train_dir).")
    flags.DEFINE_multi_string("variant", [], "field=value[,field=value...]; repeatable.")
    flags.DEFINE_integer("steps", 48, "Steps per round (a multiple of the grid update period).")
    flags.DEFINE_integer("repeats", 2, "Rounds per variant.")
    flags.DEFINE_string("data_dir", None, "The scene, if it moved since training.")


FLAGS = flags.FLAGS


def variant_config(config: Config, text: str) -> Config:
    """The config with the fields of 'field=value,field=value' changed."""
    changes = {}
    for item in filter(None, text.split(",")):
        name, _, value = item.partition("=")
        if name not in {f.name for f in dataclasses.fields(Config)}:
            raise errors.ConfigError(f"--variant={text}: {name!r} is not a config field.")
        kind = type(getattr(config, name))
        changes[name] = value.lower() in ("1", "true") if kind is bool else kind(value)
    return dataclasses.replace(config, **changes)


def main(argv: list[str]) -> None:
    del argv
    config, state = run_folder.restore_run(FLAGS.run)
    if FLAGS.data_dir:
        config = dataclasses.replace(config, data_dir=FLAGS.data_dir)
    mesh = devices.device_mesh()
    setups = []
    for text in FLAGS.variant or [""]:
        variant = variant_config(config, text)
        variant.validate()
        all_rays, all_pixels, layout, _ = ray_store.load_train_rays(variant, mesh)
        compiled = variant.for_compile()
        own = devices.replicate(jax.tree.map(np.array, state), mesh)
        own, stats = train_step.train_step(own, all_rays, all_pixels, compiled, layout)
        jax.block_until_ready(stats)  # Compiled; the state is the run's, one step on.
        setups.append(
            {
                "text": text or "(as trained)",
                "config": variant,
                "compiled": compiled,
                "data": (all_rays, all_pixels, layout),
                "state": own,
                "means": [],
            }
        )
    for _ in range(FLAGS.repeats):
        for setup in setups:
            all_rays, all_pixels, layout = setup["data"]
            start = time.perf_counter()
            for _ in range(FLAGS.steps):
                setup["state"], stats = train_step.train_step(
                    setup["state"], all_rays, all_pixels, setup["compiled"], layout
                )
            jax.block_until_ready(stats)
            setup["means"].append((time.perf_counter() - start) / FLAGS.steps)
    for setup in setups:
        rays_per_sec = setup["config"].batch_size / float(np.mean(setup["means"]))
        means = " ".join(f"{m:.4f}" for m in setup["means"])
        print(f"{setup['text']}: s/step {means}  ({rays_per_sec:.0f} rays/s)")


if __name__ == "__main__":
    define_flags()
    flags.mark_flag_as_required("run")
    app.run(lambda argv: errors.run_main(main, argv))
