"""The device memory of each paper preset, without a device.

    python -m experiments.device_memory [--presets=blender_paper,llff_paper]
        [--render_chunk=4096] [--out=docs/device_memory.json]

For each preset: its train step compiled as a GPU runs it (in the preset's groups of
--group_rays, or the whole batch in one group where that is 0, as the samplers'
group_size does off a CPU) against the training rays of the paper's
scene held on the device, and one render chunk compiled the same way. Both are
lowered from shapes alone (nothing of the size of a scene is allocated) and compiled
by this machine's XLA; memory_analysis() gives the buffers it assigns: the step's
arguments (train state and ray store), its temporaries and its outputs beyond those
donated back. A GPU's XLA assigns buffers for the same program, with its own fusions,
so the figures are an estimate of what a GPU needs, good to tens of percent, not a
measurement of one. Prints a markdown table and writes a JSON record.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
from absl import app, flags

from jaxnerf import config as config_lib
from jaxnerf import config_flags
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.nerf import model
from jaxnerf.nerf.rays import Rays
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.training import train_step

EXPERIMENTS = pathlib.Path(__file__).resolve().parent
PAPER_PRESETS = (
    "blender_paper", "blender_paper_original", "blender_paper_occupancy", "llff_paper",
    "deepvoxels_paper",
)  # fmt: skip
# Each dataset's paper scene: (name, training views, height, width at factor 1); the
# preset's --factor divides the sides. Blender: 100 views at 800x800. LLFF: fern's 20
# photos of 4032x3024 less every 8th held out (the largest LLFF scenes have about 3
# times as many). DeepVoxels: 479 views at 512x512.
PAPER_SCENES = {
    "blender": ("lego", 100, 800, 800),
    "llff": ("fern", 17, 3024, 4032),
    "deepvoxels": ("greek", 479, 512, 512),
}
# The memory of the commonest data-centre and desktop GPUs, and the part of it jax
# takes for its pool at start (XLA_PYTHON_CLIENT_MEM_FRACTION's default, 75%); the test
# keeps every paper preset's step within that part.
COMMON_GPU_BYTES = 16 * 10**9
JAX_POOL_FRACTION = 0.75


@dataclasses.dataclass(frozen=True)
class ProgramMemory:
    """XLA's buffer assignment for one compiled program, in bytes."""

    arguments: int
    outputs: int
    aliased: int
    temporaries: int

    @property
    def peak(self) -> int:
        """Every buffer the program holds at once at most: its arguments, the
        outputs not written over donated arguments, and its temporaries."""
        return self.arguments + self.outputs - self.aliased + self.temporaries


def _memory(compiled) -> ProgramMemory:
    analysis = compiled.memory_analysis()
    return ProgramMemory(
        arguments=int(analysis.argument_size_in_bytes),
        outputs=int(analysis.output_size_in_bytes),
        aliased=int(analysis.alias_size_in_bytes),
        temporaries=int(analysis.temp_size_in_bytes),
    )


def preset_config(name: str) -> config_lib.Config:
    """The preset as a GPU compiles it: one group of the whole batch."""
    values = config_flags.read_flagfile(EXPERIMENTS / f"{name}.flags")
    config = config_lib.Config(**values).for_compile()
    if config.group_rays == 0:
        config = dataclasses.replace(config, group_rays=config.batch_size)
    return config


def _ray_shapes(num_rays: int) -> Rays:
    vector = jax.ShapeDtypeStruct((num_rays, 3), jnp.float32)
    return Rays(vector, vector, vector)


def train_step_memory(config: config_lib.Config, num_rays: int) -> ProgramMemory:
    """The train step's buffers with num_rays training rays on the device."""
    channels = 4 if config.random_background else 3
    pixels = jax.ShapeDtypeStruct((num_rays, channels), jnp.float32)
    state = train_step.state_shapes(config)
    lowered = train_step.train_step.lower(state, _ray_shapes(num_rays), pixels, config)
    return _memory(lowered.compile())


def render_chunk_memory(config: config_lib.Config, chunk: int) -> ProgramMemory:
    """One render chunk of `chunk` rays, in the preset's groups, as a GPU renders it."""
    render_config = config.for_rendering()
    trained = train_step.state_shapes(config).model
    lowered = model.render_chunk.lower(trained, _ray_shapes(chunk), render_config, None)
    return _memory(lowered.compile())


def paper_scene(config: config_lib.Config) -> tuple[str, int, int, int]:
    """(name, views, height, width) of the preset's paper scene at its --factor."""
    scene, images, height, width = PAPER_SCENES[config.dataset]
    return scene, images, height // config.factor, width // config.factor


def preset_memory(name: str, render_chunk: int) -> dict:
    """The preset's train step and render chunk on its paper scene, in bytes."""
    config = preset_config(name)
    scene, images, height, width = paper_scene(config)
    num_rays = images * height * width
    step = train_step_memory(config, num_rays)
    render = render_chunk_memory(config, render_chunk)
    return {
        "preset": name,
        "batch_size": config.batch_size,
        "samples_per_ray": sampler_for(config).sizing_samples_per_ray(config),
        "scene": f"{scene}: {images} views at {width}x{height}",
        "train_rays": num_rays,
        "step": dataclasses.asdict(step) | {"peak": step.peak},
        "render_chunk": render_chunk,
        "render": dataclasses.asdict(render) | {"peak": render.peak},
    }


def _gib(value: int) -> str:
    return f"{value / 2**30:.2f}"


def table(records: list[dict]) -> str:
    """The records as a markdown table, in GiB."""
    lines = [
        "| preset | batch | samples/ray | paper scene | state + rays | step temporaries "
        "| step peak | render chunk | render peak |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        lines.append(
            f"| `{r['preset']}` | {r['batch_size']} | {r['samples_per_ray']} | {r['scene']} "
            f"| {_gib(r['step']['arguments'])} | {_gib(r['step']['temporaries'])} "
            f"| {_gib(r['step']['peak'])} | {r['render_chunk']} rays "
            f"| {_gib(r['render']['peak'])} |"
        )
    return "\n".join(lines)


def define_flags() -> None:
    flags.DEFINE_list("presets", list(PAPER_PRESETS), "Presets (experiments/<name>.flags).")
    flags.DEFINE_integer("render_chunk", 4096, "Rays of the render chunk measured.")
    flags.DEFINE_string("out", "", "JSON record to write (none when empty).")


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    records = []
    for name in FLAGS.presets:
        if not (EXPERIMENTS / f"{name}.flags").is_file():
            raise ConfigError(
                f"--presets: no preset experiments/{name}.flags; the presets are {PAPER_PRESETS}."
            )
        records.append(preset_memory(name, FLAGS.render_chunk))
        print(f"[memory] {name}: step peak {_gib(records[-1]['step']['peak'])} GiB", flush=True)
    print(table(records))
    if FLAGS.out:
        record = {
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "how": "jax.jit(...).lower(shapes).compile().memory_analysis(); the preset's "
            "groups, the whole batch where --group_rays is 0",
            "presets": records,
        }
        pathlib.Path(FLAGS.out).write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
