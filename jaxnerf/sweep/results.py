"""The results of a sweep: each run's metrics read from its folder, and their summaries.

RunResult holds what one run produced; SettingSummary the mean and sample std over the
seeds of one setting (with a scene axis, of one scene); SceneMean the mean of those
over the scenes. report.py writes them as tables and plots.
"""

from __future__ import annotations

import dataclasses
import statistics
from collections.abc import Sequence

from jaxnerf.reports import seed_noise
from jaxnerf.sweep.axes import Axis
from jaxnerf.sweep.plan import Plan, Run
from jaxnerf.sweep.state import (
    config_conflict,
    is_finished,
    median_rays_per_sec,
    read_eval,
    read_status,
)


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What one run produced (None where it has not finished)."""

    run: Run
    finished: bool
    steps: int | None
    psnr: float | None
    ssim: float | None
    train_seconds: float | None
    rays_per_sec: float | None
    lpips: float | None = None


def collect_results(plan: Plan) -> list[RunResult]:
    """Reads every run's results from its folder, finished earlier or just now alike."""
    results = []
    for run in plan.runs:
        finished = is_finished(run, plan.eval_max_images) and not config_conflict(run)
        metrics = read_eval(run) if finished else None
        seconds = read_status(run).get("train_seconds")
        results.append(
            RunResult(
                run=run,
                finished=finished,
                steps=metrics["step"] if metrics else None,
                psnr=metrics["psnr"] if metrics else None,
                ssim=metrics["ssim"] if metrics else None,
                train_seconds=seconds if isinstance(seconds, int | float) else None,
                rays_per_sec=median_rays_per_sec(run),
                lpips=metrics.get("lpips") if metrics else None,
            )
        )
    return results


@dataclasses.dataclass(frozen=True)
class SettingSummary:
    """Mean and sample std over the finished seeds of one setting (std None below 2)."""

    setting: tuple[str, ...]
    num_runs: int
    num_finished: int
    psnr_mean: float | None
    psnr_std: float | None
    ssim_mean: float | None
    ssim_std: float | None
    train_seconds_mean: float | None
    rays_per_sec_mean: float | None
    lpips_mean: float | None = None
    lpips_std: float | None = None
    # The finished runs' PSNR, SSIM and LPIPS over seeds (seed_noise), for differences.
    spreads: tuple[seed_noise.Spread | None, ...] = (None, None, None)


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    """(mean, sample std) as seed_noise.spread gives them; (None, None) for none."""
    found = seed_noise.spread(values)
    return (found.mean, found.std) if found else (None, None)


def summarize(results: Sequence[RunResult]) -> list[SettingSummary]:
    """One SettingSummary per setting, in the plan's order."""
    groups: dict[tuple[str, ...], list[RunResult]] = {}
    for result in results:
        groups.setdefault(result.run.setting, []).append(result)
    summaries = []
    for setting, group in groups.items():
        done = [r for r in group if r.finished]
        psnr = _mean_std([r.psnr for r in done])
        ssim = _mean_std([r.ssim for r in done])
        seconds = _mean_std([r.train_seconds for r in done if r.train_seconds is not None])
        rays = _mean_std([r.rays_per_sec for r in done if r.rays_per_sec is not None])
        lpips_values = [r.lpips for r in done]
        lpips = _mean_std(lpips_values) if None not in lpips_values else (None, None)
        spreads = (
            seed_noise.spread([r.psnr for r in done]),
            seed_noise.spread([r.ssim for r in done]),
            seed_noise.spread(lpips_values) if done and None not in lpips_values else None,
        )
        summaries.append(
            SettingSummary(
                setting, len(group), len(done), *psnr, *ssim, seconds[0], rays[0], *lpips, spreads
            )
        )
    return summaries


@dataclasses.dataclass(frozen=True)
class SceneMean:
    """The mean over scenes of one setting of the axes other than "scene".

    setting: its labels on those axes, in order.
    num_finished: the scenes with a finished run of the setting, whose means (over their
      seeds) are averaged; a mean over fewer than num_scenes scenes is partial.
    """

    setting: tuple[str, ...]
    num_scenes: int
    num_finished: int
    psnr_mean: float | None
    ssim_mean: float | None


def mean_over_scenes(
    axes: Sequence[Axis], summaries: Sequence[SettingSummary]
) -> list[SceneMean] | None:
    """One SceneMean per setting of the other axes, in the plan's order (None: no scene
    axis). Each scene counts once, whatever its number of seeds."""
    names = [axis.name for axis in axes]
    if "scene" not in names:
        return None
    k = names.index("scene")
    groups: dict[tuple[str, ...], list[SettingSummary]] = {}
    for s in summaries:
        groups.setdefault(s.setting[:k] + s.setting[k + 1 :], []).append(s)
    means = []
    for setting, group in groups.items():
        done = [s for s in group if s.psnr_mean is not None]
        psnr = statistics.fmean([s.psnr_mean for s in done]) if done else None
        ssim = statistics.fmean([s.ssim_mean for s in done]) if done else None
        means.append(SceneMean(setting, len(group), len(done), psnr, ssim))
    return means


@dataclasses.dataclass(frozen=True)
class Comparison:
    """A setting against its reference (the first setting of its scene): the PSNR,
    SSIM and LPIPS differences (seed_noise; None where either side has no figure)."""

    setting: tuple[str, ...]
    reference: tuple[str, ...]
    differences: tuple[seed_noise.Difference | None, ...]


def compare_to_reference(
    axes: Sequence[Axis], summaries: Sequence[SettingSummary]
) -> list[Comparison]:
    """Each setting but the reference against the reference: the plan's first setting
    (the first point of every axis; with a scene axis, of each scene)."""
    names = [axis.name for axis in axes]
    k = names.index("scene") if "scene" in names else None
    references: dict[str, SettingSummary] = {}
    out = []
    for s in summaries:
        scene = s.setting[k] if k is not None else ""
        reference = references.setdefault(scene, s)
        if reference is s:
            continue
        differences = tuple(
            None if a is None or b is None else seed_noise.difference(a, b)
            for a, b in zip(s.spreads, reference.spreads, strict=True)
        )
        out.append(Comparison(s.setting, reference.setting, differences))
    return out
