"""The built-in scene with a background, written as a Blender-layout scene.

    python -m experiments.backdrop_scene --out=scenes/backdrop [--size=200] [--seed=0]

The textured objects of the built-in scene inside a textured backdrop three times as
far from them as the cameras (jaxnerf/scenes/ray_tracer.py, BACKDROP_RADIUS), seen
from the built-in scene's 360-degree cameras (100 training views, 8 validation, 16
test), every pixel opaque: a capture of an object with a room around it, without a
download, for experiments/unbounded_cpu.flags and docs/unbounded.md.
"""

from __future__ import annotations

import pathlib
import time

from absl import app, flags

from jaxnerf.errors import ConfigError, run_main
from jaxnerf.scenes import builtin


def define_flags() -> None:
    flags.DEFINE_string("out", None, "Scene folder to write (new or empty).")
    flags.DEFINE_integer("size", 200, "Image size in pixels (square).")
    flags.DEFINE_integer("seed", 0, "Seed of the training cameras' draw.")


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    if not FLAGS.out:
        raise ConfigError("--out=FOLDER is required: where the scene goes.")
    if FLAGS.size < 8:
        raise ConfigError(f"--size must be at least 8 pixels, got {FLAGS.size}.")
    out = pathlib.Path(FLAGS.out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"--out={out} is not empty; name a new folder.")
    start = time.perf_counter()
    builtin.write_builtin_scene(out, seed=FLAGS.seed, image_size=FLAGS.size, backdrop=True)
    print(f"Wrote {out} ({FLAGS.size}x{FLAGS.size}, 100/8/16 views) in "
          f"{time.perf_counter() - start:.0f} s. Train it with:\n"
          f"  python -m jaxnerf.train --flagfile=experiments/unbounded_cpu.flags "
          f"--data_dir={out} --train_dir=runs/{out.name}")  # fmt: skip


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
