"""experiments/benchmark.py --runs: the samplers compared on trained runs (the first test
view's render, the train step on the run's own rays, the occupancy sampler's statistics)."""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import numpy as np

from experiments.benchmark_timing import (
    EXPERIMENTS,
)
from jaxnerf import config as config_lib
from jaxnerf import config_flags, devices
from jaxnerf.nerf import model
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.runs import run_folder
from jaxnerf.scenes import datasets
from jaxnerf.training import ray_store, train_step


def time_run_render(config: config_lib.Config, state: train_step.TrainState, repeats: int) -> dict:
    """The first test view of a run, rendered at full resolution as eval does (one
    warm-up render to compile, then the median of `repeats`)."""
    split = datasets.load_split(config, "test")
    height, width = split.height, split.width
    view = datasets.camera_rays(height, width, split.focal, split.camera_to_worlds[0], config)

    def render() -> dict:
        return model.render_image(state.model, view, config, 0, None)

    start = time.perf_counter()
    out = render()  # render_image returns numpy arrays: the work is done.
    compile_seconds = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = render()
        times.append(time.perf_counter() - start)
    seconds = float(np.median(times))
    result = {
        "image": split.names[0],
        "height": height,
        "width": width,
        "compile_seconds": compile_seconds,
        "seconds_per_image": seconds,
        "rays_per_sec": height * width / seconds,
        "mean_acc": float(np.mean(out["acc"])),
    }
    evaluations = sampler_for(config).evaluations_per_ray(out, config)
    result["evals_per_ray"] = float(np.mean(evaluations))
    result["rays_empty"] = float(np.mean(evaluations == 0))
    return result


def time_run_train_step(
    config: config_lib.Config, state: train_step.TrainState, steps: int
) -> tuple[dict, train_step.TrainState]:
    """The train step on the run's training rays, called exactly as jaxnerf/train.py
    calls it (the state replicated over the device mesh and donated to each step):
    one warm-up step, then the median seconds of `steps` and, for the occupancy
    sampler, the means of its per-batch statistics. Returns the figures and the
    state after the last step (the one passed in is consumed)."""
    mesh = devices.device_mesh()
    all_rays, all_pixels, layout, _ = ray_store.load_train_rays(config, mesh)
    compile_config = config.for_compile()
    state = devices.replicate(state, mesh)
    start = time.perf_counter()
    state, stats = train_step.train_step(state, all_rays, all_pixels, compile_config, layout)
    jax.block_until_ready(stats)
    compile_seconds = time.perf_counter() - start
    times, history = [], []
    for _ in range(steps):
        start = time.perf_counter()
        state, stats = train_step.train_step(state, all_rays, all_pixels, compile_config, layout)
        stats = jax.device_get(stats)
        times.append(time.perf_counter() - start)
        history.append(stats)
    seconds = float(np.median(times))
    result = {
        "compile_seconds": compile_seconds,
        "seconds_per_step": seconds,
        "rays_per_sec": config.batch_size / seconds,
        "batch_size": config.batch_size,
        "psnr": float(np.mean([s["psnr"] for s in history])),
    }
    sampler = sampler_for(config)
    result["evals_per_ray"] = float(
        np.mean([sampler.step_evaluations_per_ray(s, config) for s in history])
    )
    # Every ray of a sampler without a budget fits, and none is empty.
    for name, everywhere in (("rays_empty", 0.0), ("rays_fit", 1.0), ("grid_occupied", None)):
        if name in history[0]:
            result[name] = float(np.mean([s[name] for s in history]))
        elif everywhere is not None:
            result[name] = everywhere
    if sampler.kind.grouping_changes_training:  # A budget of samples per ray.
        result["budget_per_ray"] = sampler.sizing_samples_per_ray(config)
    return result, state


def compare_run(
    train_dir: str, steps: int, render_repeats: int, compaction: str | None = None
) -> dict:
    """Restores a trained run, renders its first test view, then times its train step.

    compaction: for an occupancy run, train with this --compaction instead of the run's.
    """
    config, state = run_folder.restore_run(train_dir)
    sampler = config.sampler
    if compaction and compaction in config.sampler_kind.compactions:
        config = dataclasses.replace(config, compaction=compaction)
        sampler = f"occupancy ({compaction})"
    entry = {"train_dir": train_dir, "sampler": sampler, "step": int(state.step)}
    entry["render"] = time_run_render(config, state, render_repeats)
    entry["train"], _ = time_run_train_step(config, state, steps)
    return entry


def _percent(fraction: float) -> str:
    return f"{100 * fraction:.1f}%"


def sampler_line(entry: dict) -> str:
    """One run's figures on one line."""
    train, render = entry["train"], entry["render"]
    line = (
        f"[samplers {entry['train_dir']}] {entry['sampler']} at step {entry['step']}: train "
        f"{train['seconds_per_step']:.3f} s/step, {train['rays_per_sec']:.0f} rays/s, "
        f"{train['evals_per_ray']:.1f} evals/ray, {_percent(train['rays_empty'])} of rays "
        f"with no sample"
    )
    if "budget_per_ray" in train:
        line += (
            f", {_percent(train['rays_fit'])} fit (budget {train['budget_per_ray']}/ray, "
            f"{_percent(train['grid_occupied'])} of the grid occupied)"
        )
    return line + (
        f"; render {render['width']}x{render['height']} {render['seconds_per_image']:.2f} "
        f"s/image, {render['rays_per_sec']:.0f} rays/s, {render['evals_per_ray']:.1f} "
        f"evals/ray, {_percent(render['rays_empty'])} of rays with no sample"
    )


def sampler_table(entries: list[dict]) -> str:
    """The comparison as a markdown table, one row per run."""
    header = (
        "| run | sampler | train rays/s | evals/ray (train batch) | rays with no sample "
        "(train) | render s/image (H x W) | evals/ray (test image) | rays with no sample "
        "(test) |"
    )
    rows = [header, "|" + "---|" * 8]
    for entry in entries:
        train, render = entry["train"], entry["render"]
        rows.append(
            f"| {entry['train_dir']} | {entry['sampler']} | {train['rays_per_sec']:.0f} | "
            f"{train['evals_per_ray']:.1f} | {_percent(train['rays_empty'])} | "
            f"{render['seconds_per_image']:.2f} ({render['height']} x {render['width']}) | "
            f"{render['evals_per_ray']:.1f} | {_percent(render['rays_empty'])} |"
        )
    return "\n".join(rows)


def time_paper_network_render(train_dir: str, repeats: int) -> dict:
    """The first test view of an occupancy run rendered with its grid but with the
    paper's network (8x256, freshly initialised, so nearly transparent: rays seldom
    stop early). Every kept step is then evaluated, an upper bound on the work of a
    trained paper-size network on the same grid."""
    config, state = run_folder.restore_run(train_dir)
    paper = config_flags.read_flagfile(EXPERIMENTS / "blender_paper.flags")
    names = ("net_depth", "net_width", "skip_layer", "net_width_viewdirs", "num_freqs_xyz")
    network = {name: paper[name] for name in (*names, "num_freqs_dir")}
    config = dataclasses.replace(config, mixed_precision=False, **network)
    params = train_step.init_state(config).params
    result = time_run_render(config, dataclasses.replace(state, params=params), repeats)
    print(
        f"[samplers {train_dir}] its grid with the paper network: "
        f"{result['seconds_per_image']:.2f} s/image ({result['width']}x{result['height']}), "
        f"{result['evals_per_ray']:.1f} evals/ray",
        flush=True,
    )
    return result


def compare_samplers(
    train_dirs: list[str],
    steps: int,
    render_repeats: int,
    compactions: list[str],
    paper_network: bool,
) -> dict:
    """compare_run for each run (each of `compactions` for occupancy runs); prints a line
    per run, then the table; with `paper_network` also the first occupancy run's view
    rendered by the paper's network (time_paper_network_render)."""
    entries, grid_runs = [], []
    for train_dir in train_dirs:
        config = config_lib.Config.load(pathlib.Path(train_dir) / "config.json")
        if config.sampler_kind.covers_grid_box:  # The occupancy sampler's: it has a grid.
            grid_runs.append(train_dir)
        chosen = compactions if config.sampler_kind.compactions else []
        for compaction in chosen or [None]:
            entries.append(compare_run(train_dir, steps, render_repeats, compaction))
            print(sampler_line(entries[-1]), flush=True)
    table = sampler_table(entries)
    print("\n" + table + "\n", flush=True)
    report = {"runs": entries, "table": table}
    if paper_network and grid_runs:
        report["paper_network_render"] = time_paper_network_render(grid_runs[0], render_repeats)
    return report
