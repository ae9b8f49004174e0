"""Speed of the train step and the renderer against this machine's matmul peak.

    python -m experiments.benchmark [--presets=blender_paper,blender_cpu]
        [--batch_size=1024] [--steps=5] [--memory_batch_sizes=1024,4096]

In one process and one run: the dense fp32 (and bf16) matmul peak measured with
jax, sampled at the start and at the end; for each preset the jitted train step
(compile time, median seconds per step after warm-up, rays/s, XLA's FLOP count of
the step, achieved GFLOP/s and its fraction of the peak), the plain NeRF step of
jaxnerf/nerf/reference.py on the same batch (the straightforward jit the fast one is
tested against), the step with --mixed_precision, and rendering a 200x200 image
the same way; then the train step's memory (XLA's buffer assignment, and the peak
resident set of a child process that runs it) at each memory batch size. Prints a
table and writes benchmark.json. Ratios are what to compare: this machine is shared
and noisy, so quote medians measured in the same run; each fraction of the peak is
given twice, against the run's median peak and against a peak sampled right after
each timed repeat (the steadier of the two when the machine's speed drifts).

    python -m experiments.benchmark --runs=runs/lego_h,runs/lego_o [--steps=5]
        [--render_repeats=1]

compares samplers on trained runs instead (random parameters say nothing about
how much empty space an occupancy grid skips): for each run folder, its newest
checkpoint renders the first test view at full resolution (median seconds per
image after a warm-up render; for the occupancy sampler the network evaluations per
ray of the image and the fraction of its rays with none), then the jitted train
step runs on the run's training rays exactly as jaxnerf/train.py calls it (median
seconds per step after a warm-up step, rays/s; for the occupancy sampler the means
over the timed steps of its samples_per_ray, rays_empty and rays_fit statistics).
Prints one line per run and a markdown table, and writes them under "samplers";
the preset timings and the memory check are skipped unless --presets is given.

    python -m experiments.benchmark --presets= --memory_batch_sizes= [--encoding_points=65536]

times the encodings and networks alone (with --presets too, after them), in ns per
sample: the positional encoding; the hash encoding of --encoding_preset (forward, and
forward with the table's gradient) with its custom backward pass, with jax's own
autodiff of the same forward, and with the gather laid out point-major ([n, L, 8]
instead of [L, 8, n]); the MLPs of --mlp_preset (the positional one) and of the hash
preset, forward and with their parameters' gradient; and both fields whole (encoding
and MLP). Every timed figure in benchmark.json carries the machine beside it (CPU
model, core count, jax version): figures from different machines do not compare.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import resource
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from experiments.benchmark_fields import time_encodings
from experiments.benchmark_samplers import compare_samplers
from experiments.benchmark_timing import (
    EXPERIMENTS,
    matmul_peak,
    median_seconds,
    preset_config,
    synthetic_rays,
    timed_with_peak,
    xla_flops,
)
from jaxnerf import config as config_lib
from jaxnerf import devices
from jaxnerf.errors import run_main
from jaxnerf.nerf import model, rays, reference
from jaxnerf.nerf.samplers import hierarchical
from jaxnerf.nerf.samplers.base import group_size
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.reports import run_folders
from jaxnerf.runs import run_folder
from jaxnerf.training import train_step


def define_flags() -> None:
    """The flags, defined only when run as a script (tests import the module)."""
    flags.DEFINE_list("presets", ["blender_paper", "blender_cpu"], "Presets in experiments/.")
    flags.DEFINE_integer("batch_size", 1024, "Rays per train step for the timing.")
    flags.DEFINE_integer("steps", 5, "Timed train steps per preset (after one warm-up).")
    flags.DEFINE_integer("render_size", 200, "Rendered image side, in pixels.")
    flags.DEFINE_integer("render_repeats", 1, "Timed renders per preset.")
    flags.DEFINE_list("memory_batch_sizes", ["1024", "4096"], "Batch sizes for the memory check.")
    flags.DEFINE_string("memory_preset", "blender_paper", "Preset for the memory check.")
    flags.DEFINE_bool("child_rss", True, "Measure peak RSS in a child process per batch size.")
    flags.DEFINE_bool("plain", True, "Also time the plain step of jaxnerf/nerf/reference.py.")
    flags.DEFINE_bool("mixed", True, "Also time the train step with --mixed_precision.")
    flags.DEFINE_string("out", "benchmark.json", "Where to write the figures.")
    flags.DEFINE_list(
        "runs", [], "Train dirs of trained runs: compare their samplers (train step, render)."
    )
    flags.DEFINE_list(
        "compactions",
        [],
        "With --runs: time the train step of occupancy runs with each of these --compaction "
        "values (packed, per_ray) instead of the run's own.",
    )
    flags.DEFINE_bool(
        "paper_network",
        True,
        "With --runs: also render the first occupancy run's test view with its grid and the "
        "paper's network (an upper bound of that network's render time on the grid).",
    )
    flags.DEFINE_integer(
        "encoding_points", 65536, "Points per call of the encoding and network timings (0: none)."
    )
    flags.DEFINE_string("encoding_preset", "blender_cpu_hash", "The hash encoding's preset.")
    flags.DEFINE_string("mlp_preset", "blender_cpu_occupancy", "The positional network's preset.")
    flags.DEFINE_integer("encoding_repeats", 5, "Timed calls per encoding figure.")
    flags.DEFINE_string("_memory_child", "", "Internal: run one memory probe 'preset:batch'.")


def _ungrouped(config: config_lib.Config, rays_at_once: int) -> config_lib.Config:
    return dataclasses.replace(config, group_rays=rays_at_once)


def time_train_step(config: config_lib.Config, steps: int) -> dict:
    """The train step as training runs it; its FLOPs from XLA's analysis of the same
    step compiled without groups (XLA counts a loop's body once, not per trip)."""
    all_rays = synthetic_rays(65536)
    # Premultiplied colour and alpha where the preset composites on random backgrounds.
    channels = 4 if config.random_background else 3
    all_pixels = jnp.asarray(np.random.default_rng(2).random((65536, channels)), jnp.float32)
    state = train_step.init_state(config)
    start = time.perf_counter()
    compiled = train_step.train_step.lower(state, all_rays, all_pixels, config).compile()
    compile_seconds = time.perf_counter() - start
    whole = _ungrouped(config, config.batch_size)
    flops = xla_flops(train_step.train_step.lower(state, all_rays, all_pixels, whole).compile())
    memory = compiled.memory_analysis()
    holder = {"state": state}

    def one_step():
        holder["state"], stats = compiled(holder["state"], all_rays, all_pixels)
        return stats

    jax.block_until_ready(one_step())
    dtype = jnp.bfloat16 if config.mixed_precision else jnp.float32
    timed = timed_with_peak(one_step, steps, flops, dtype)
    seconds = timed["seconds"]
    return {
        "compile_seconds": compile_seconds,
        "seconds_per_step": seconds,
        "paired_fraction_of_peak": timed["paired_fraction"],
        "rays_per_sec": config.batch_size / seconds,
        "rays_per_group": group_size(sampler_for(config), config.batch_size, config),
        "gflop_per_step": flops / 1e9,
        "gflops": flops / seconds / 1e9,
        "temp_bytes": getattr(memory, "temp_size_in_bytes", None),
    }


def time_plain_step(config: config_lib.Config, steps: int) -> dict:
    """The plain NeRF step of jaxnerf/nerf/reference.py (a straightforward jit), same batch."""
    batch = synthetic_rays(config.batch_size)
    pixels = jnp.asarray(np.random.default_rng(2).random((config.batch_size, 3)), jnp.float32)
    noise = hierarchical.draw_noise(jax.random.key(0), config.batch_size, config)
    state = train_step.init_state(config)
    step = jax.jit(reference.train_step, static_argnames="config")
    compiled = step.lower(state, batch, pixels, noise, config).compile()
    seconds = median_seconds(lambda: compiled(state, batch, pixels, noise), steps)
    return {"seconds_per_step": seconds, "rays_per_sec": config.batch_size / seconds}


def _image_rays(size: int) -> rays.Rays:
    focal = 0.5 * size / np.tan(0.5 * 0.6911112070083618)
    pose = np.array([[1, 0, 0, 0], [0, 0, -1, -4.0], [0, 1, 0, 0]], np.float32)
    return rays.generate_rays(size, size, focal, pose)


def time_render(config: config_lib.Config, size: int, repeats: int) -> dict:
    """Rendering an image with the chunk chosen from free memory, as eval does (the
    occupancy sampler through its initial grid, every cell occupied: an upper bound)."""
    trained = train_step.init_state(config).model
    image_rays = _image_rays(size)
    chunk = model.auto_chunk(size * size, config)
    flat = jax.tree.map(lambda x: x.reshape(-1, 3), image_rays)
    # FLOPs are linear in the rays: XLA's count for 1024 rays rendered without groups.
    probe = jax.tree.map(lambda x: x[:1024], flat)
    probe_flops = xla_flops(
        model.render_chunk.lower(trained, probe, _ungrouped(config, 1024), None).compile()
    )
    flops = probe_flops * size * size / 1024
    start = time.perf_counter()
    jax.block_until_ready(
        model.render_chunk(trained, jax.tree.map(lambda x: x[:chunk], flat), config, None)
    )
    compile_seconds = time.perf_counter() - start  # Compiling and one chunk.
    timed = timed_with_peak(
        lambda: model.render_image(trained, image_rays, config, chunk, None),
        repeats,
        flops,
        jnp.float32,
    )
    seconds = timed["seconds"]
    return {
        "chunk": chunk,
        "paired_fraction_of_peak": timed["paired_fraction"],
        "compile_seconds": compile_seconds,
        "seconds_per_image": seconds,
        "rays_per_sec": size * size / seconds,
        "gflop_per_image": flops / 1e9,
        "gflops": flops / seconds / 1e9,
    }


def _peak_rss_bytes() -> int:
    """This process's peak resident set. VmHWM, not getrusage: Linux carries ru_maxrss
    over from the parent through fork and exec, so a child started by a large parent
    would report the parent's peak."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def memory_child(spec: str) -> None:
    """Runs two train steps and prints the process's peak RSS (for the parent)."""
    name, batch = spec.split(":")
    config = preset_config(name, int(batch))
    all_rays = synthetic_rays(65536)
    all_pixels = jnp.zeros((65536, 3), jnp.float32)
    state = train_step.init_state(config)
    for _ in range(2):
        state, stats = train_step.train_step(state, all_rays, all_pixels, config)
    jax.block_until_ready(stats)
    print(json.dumps({"max_rss_bytes": _peak_rss_bytes()}))


def child_peak_rss(name: str, batch: int) -> float | None:
    result = subprocess.run(
        [sys.executable, "-m", "experiments.benchmark", f"--_memory_child={name}:{batch}"],
        capture_output=True,
        text=True,
        cwd=EXPERIMENTS.parent,
    )
    for line in result.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            return json.loads(line)["max_rss_bytes"]
    print(result.stderr[-2000:], file=sys.stderr)
    return None


def _peak_samples(dtype, count: int) -> list[float]:
    return [matmul_peak(dtype, repeats=5) for _ in range(count)]


def time_preset(name: str) -> tuple[dict, dict]:
    """A preset's train step (and, as the flags ask, its plain and mixed-precision
    steps) and render, each printed: (train entries by name, render entry)."""
    FLAGS = flags.FLAGS
    entries = {}
    config = preset_config(name, FLAGS.batch_size)
    train = time_train_step(config, FLAGS.steps)
    entries[name] = train
    print(
        f"[train {name}] batch {config.batch_size}: {train['seconds_per_step']:.3f} s/step, "
        f"{train['rays_per_sec']:.0f} rays/s, {train['gflop_per_step']:.1f} GFLOP/step, "
        f"{train['gflops']:.1f} GFLOP/s (compile {train['compile_seconds']:.1f} s, "
        f"{train['rays_per_group']} rays per group)",
        flush=True,
    )
    if FLAGS.plain:
        plain = time_plain_step(config, max(2, FLAGS.steps // 2))
        plain["speedup_of_fast_step"] = plain["seconds_per_step"] / train["seconds_per_step"]
        entries[name + ":plain"] = plain
        print(
            f"[train {name}, plain reference] {plain['seconds_per_step']:.3f} s/step, "
            f"{plain['rays_per_sec']:.0f} rays/s; the fast step is "
            f"{plain['speedup_of_fast_step']:.2f}x as fast",
            flush=True,
        )
    if FLAGS.mixed:
        mixed = time_train_step(dataclasses.replace(config, mixed_precision=True), FLAGS.steps)
        mixed["speedup_over_fp32"] = train["seconds_per_step"] / mixed["seconds_per_step"]
        entries[name + ":mixed_precision"] = mixed
        print(
            f"[train {name}, mixed precision] {mixed['seconds_per_step']:.3f} s/step, "
            f"{mixed['rays_per_sec']:.0f} rays/s: {mixed['speedup_over_fp32']:.2f}x fp32",
            flush=True,
        )
    render = time_render(config, FLAGS.render_size, FLAGS.render_repeats)
    print(
        f"[render {name}] {FLAGS.render_size}x{FLAGS.render_size}: "
        f"{render['seconds_per_image']:.2f} s/image, {render['rays_per_sec']:.0f} rays/s, "
        f"{render['gflops']:.1f} GFLOP/s (chunk {render['chunk']} rays)",
        flush=True,
    )
    return entries, render


def measure_memory(preset: str, batch_sizes: list[int], child_rss: bool) -> dict:
    """The train step's memory at each batch size, each printed: XLA's temporary
    buffers and (with child_rss) the peak resident set of a child running it."""
    report = {}
    for batch in batch_sizes:
        config = preset_config(preset, batch)
        state = train_step.init_state(config)
        all_rays = synthetic_rays(batch)
        lowered = train_step.train_step.lower(state, all_rays, jnp.zeros((batch, 3)), config)
        analysis = lowered.compile().memory_analysis()
        entry = {"xla_temp_bytes": getattr(analysis, "temp_size_in_bytes", None)}
        if child_rss:
            entry["peak_rss_bytes"] = child_peak_rss(preset, batch)
        report[f"{preset}@{batch}"] = entry
        figures = ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in entry.items() if v)
        print(f"[memory {preset}] batch {batch}: {figures}", flush=True)
    return report


def matmul_peaks(fp32_samples: list[float], bf16_samples: list[float] | str) -> dict:
    """The peaks sampled at the start with those sampled now, by their medians (bf16's
    is the reason it is unsupported, if it is); prints them."""
    fp32_samples += _peak_samples(jnp.float32, 3)
    if not isinstance(bf16_samples, str):
        bf16_samples += _peak_samples(jnp.bfloat16, 3)
    peak = float(np.median(fp32_samples))
    peaks = {
        "float32": peak,
        "float32_samples": fp32_samples,
        "bfloat16": bf16_samples
        if isinstance(bf16_samples, str)
        else float(np.median(bf16_samples)),
    }
    print(
        f"fp32 matmul peak: median {peak:.1f} GFLOP/s of {len(fp32_samples)} samples "
        f"({min(fp32_samples):.0f}-{max(fp32_samples):.0f}); bf16: {peaks['bfloat16']}"
    )
    return peaks


def add_fractions_of_peak(report: dict) -> None:
    """Sets fraction_of_peak in each timing of report's train and render (against the
    bf16 peak for mixed precision, where measured) and prints them."""
    peak = report["matmul_peak_gflops"]["float32"]
    bf16_peak = report["matmul_peak_gflops"]["bfloat16"]
    print("\nFractions of the matmul peak (fp32; bf16 for mixed precision):")
    for group in ("train", "render"):
        for name, entry in report[group].items():
            if "gflops" not in entry:
                continue
            reference_peak = peak
            if name.endswith(":mixed_precision") and not isinstance(bf16_peak, str):
                reference_peak = bf16_peak
            entry["fraction_of_peak"] = entry["gflops"] / reference_peak
            print(
                f"  {group} {name}: {100 * entry['fraction_of_peak']:.0f}% of the run's median "
                f"peak, {100 * entry['paired_fraction_of_peak']:.0f}% of the peak sampled "
                "right after each timing"
            )


# The report's sections of timed figures, each a dict of entries (dicts).
_TIMED_SECTIONS = ("train", "render", "memory", "encodings")


def with_machine(report: dict) -> dict:
    """The report with the machine beside every timed figure: in each entry of the
    timed sections and of the sampler comparison (a figure copied out of the file
    keeps its CPU)."""
    info = report["machine"]
    for section in _TIMED_SECTIONS:
        for entry in report.get(section, {}).values():
            if isinstance(entry, dict):
                entry["machine"] = info
    samplers = report.get("samplers", {})
    for entry in [*samplers.get("runs", []), samplers.get("paper_network_render")]:
        if isinstance(entry, dict):
            entry["machine"] = info
    return report


def write_report(report: dict, out: str) -> None:
    pathlib.Path(out).write_text(json.dumps(with_machine(report), indent=2) + "\n")
    print(f"Wrote {out}")


def main(argv: list[str]) -> None:
    del argv
    FLAGS = flags.FLAGS
    if FLAGS._memory_child:
        memory_child(FLAGS._memory_child)
        return
    report = {"machine": devices.machine()}
    print(f"Machine: {devices.machine_line(report['machine'])}", flush=True)
    if FLAGS.runs:
        run_folder.quiet_library_logs()  # Orbax logs each restore at INFO.
        report["samplers"] = compare_samplers(
            run_folders.folder_list(FLAGS.runs),
            FLAGS.steps,
            FLAGS.render_repeats,
            FLAGS.compactions,
            FLAGS.paper_network,
        )
        if not FLAGS["presets"].present:  # The comparison alone.
            write_report(report, FLAGS.out)
            return
    # The peak is sampled at the start and again at the end; the median of all samples
    # is the reference, so a slow (shared) moment at one end weighs less.
    fp32_samples = _peak_samples(jnp.float32, 3)
    try:
        bf16_samples = _peak_samples(jnp.bfloat16, 3)
    except Exception as e:  # Some backends lack bf16 dots; the report says so.
        bf16_samples = f"unsupported ({e.__class__.__name__})"
    print(f"fp32 matmul peak samples: {', '.join(f'{x:.0f}' for x in fp32_samples)} GFLOP/s")

    report["train"], report["render"] = {}, {}
    for name in FLAGS.presets:
        train_entries, report["render"][name] = time_preset(name)
        report["train"].update(train_entries)
    batch_sizes = [] if FLAGS.runs else [int(b) for b in FLAGS.memory_batch_sizes]
    report["memory"] = measure_memory(FLAGS.memory_preset, batch_sizes, FLAGS.child_rss)
    if FLAGS.encoding_points:
        report["encodings"] = time_encodings(
            FLAGS.encoding_points,
            FLAGS.encoding_repeats,
            FLAGS.encoding_preset,
            FLAGS.mlp_preset,
            FLAGS.batch_size,
        )
    report["matmul_peak_gflops"] = matmul_peaks(fp32_samples, bf16_samples)
    add_fractions_of_peak(report)
    write_report(report, FLAGS.out)


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
