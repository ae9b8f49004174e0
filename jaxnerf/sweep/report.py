"""The report of a sweep: results.csv, results_summary.csv, results.md and the plots.

Writes the tables (CSV numbers in full, Markdown rounded) and, with matplotlib, one
psnr_vs_<axis>.png per axis. A sweep over several scenes has a "scene" column in each,
per-scene rows in the summary, and results_scene_mean.csv, the mean over the scenes.
"""

from __future__ import annotations

import csv
import pathlib
from collections.abc import Sequence

from jaxnerf.reports import paper_figures, seed_noise
from jaxnerf.sweep.plan import Plan
from jaxnerf.sweep.results import (
    RunResult,
    SceneMean,
    SettingSummary,
    collect_results,
    compare_to_reference,
    mean_over_scenes,
    summarize,
)

# Columns that are timings: they differ between identical runs.
TIMING_COLUMNS = ("train_seconds", "rays_per_sec")


def _csv_number(value: float | None, digits: int | None = None) -> str:
    if value is None:
        return ""
    return repr(float(value)) if digits is None else f"{value:.{digits}f}"


def _cell(mean: float | None, std: float | None, digits: int) -> str:
    if mean is None:
        return "-"
    return f"{mean:.{digits}f}" if std is None else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _write_runs_csv(
    path: pathlib.Path, axis_names: list[str], results: Sequence[RunResult]
) -> None:
    """results.csv: one row per run."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["run", *axis_names, "seed", "finished", "steps", "psnr", "ssim", "lpips"]
            + list(TIMING_COLUMNS)
        )
        for r in results:
            writer.writerow(
                [
                    r.run.name,
                    *r.run.setting,
                    r.run.seed,
                    "yes" if r.finished else "no",
                    r.steps if r.steps is not None else "",
                    _csv_number(r.psnr),
                    _csv_number(r.ssim),
                    _csv_number(r.lpips),
                    _csv_number(r.train_seconds, 1),
                    _csv_number(r.rays_per_sec, 0),
                ]
            )


def _write_summary_csv(
    path: pathlib.Path, axis_names: list[str], summaries: Sequence[SettingSummary]
) -> None:
    """results_summary.csv: one row per setting."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [*axis_names, "runs", "finished", "psnr_mean", "psnr_std", "ssim_mean", "ssim_std"]
            + ["lpips_mean", "lpips_std", "train_seconds_mean", "rays_per_sec_mean"]
        )
        for s in summaries:
            writer.writerow(
                [*s.setting, s.num_runs, s.num_finished]
                + [_csv_number(v) for v in (s.psnr_mean, s.psnr_std, s.ssim_mean, s.ssim_std)]
                + [_csv_number(s.lpips_mean), _csv_number(s.lpips_std)]
                + [_csv_number(s.train_seconds_mean, 1), _csv_number(s.rays_per_sec_mean, 0)]
            )


def _write_scene_mean_csv(
    path: pathlib.Path, axis_names: list[str], means: Sequence[SceneMean]
) -> None:
    """results_scene_mean.csv: one row per setting of the axes other than scene."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*axis_names, "scenes", "finished", "psnr_mean", "ssim_mean"])
        for m in means:
            writer.writerow(
                [*m.setting, m.num_scenes, m.num_finished]
                + [_csv_number(m.psnr_mean), _csv_number(m.ssim_mean)]
            )


def _md_scenes(plan: Plan) -> str:
    """The intro's words on the scenes: which, and which were skipped and why."""
    names = ", ".join(f"`{name}`" for name in plan.description["scene"].split(", "))
    if not plan.scenes:
        return f"Scene {names}"
    text = f"Scenes {names}"
    if plan.skipped_scenes:
        skipped = "; ".join(f"`{path}` ({why})" for path, why in plan.skipped_scenes)
        text += f" (skipped: {skipped})"
    return text


def _md_intro(plan: Plan, results: Sequence[RunResult], command: str) -> list[str]:
    """results.md's title, command and what the numbers are, up to the first table."""
    finished = sum(r.finished for r in results)
    which = f"the first {plan.eval_max_images}" if plan.eval_max_images else "all"
    d = plan.description
    return [
        "# Sweep results",
        "",
        f"    {command}",
        "",
        f"{_md_scenes(plan)}; base `{d['base']}`; "
        f"overrides `{' '.join(d['sets']) or '(none)'}`; seeds {d['seeds']}; "
        f"test PSNR/SSIM on {which} test images. "
        f"{finished} of {len(results)} runs finished.",
        "Train s is the wall time of the training processes, rays/s the median of the "
        "logged rates: timings, which vary between identical runs.",
        "",
        "## Mean over seeds (± sample std)",
        "",
    ]


def _md_summary_table(axis_names: list[str], summaries: Sequence[SettingSummary]) -> list[str]:
    """The Markdown table of the settings: mean (± sample std) over their seeds."""
    return _md_table(
        [*axis_names, "seeds", "test PSNR", "test SSIM", "test LPIPS", "train s", "train rays/s"],
        [
            [
                *s.setting,
                f"{s.num_finished}/{s.num_runs}",
                _cell(s.psnr_mean, s.psnr_std, 2),
                _cell(s.ssim_mean, s.ssim_std, 4),
                _cell(s.lpips_mean, s.lpips_std, 4),
                _cell(s.train_seconds_mean, None, 0),
                _cell(s.rays_per_sec_mean, None, 0),
            ]
            for s in summaries
        ],
    )


def _md_runs_table(results: Sequence[RunResult]) -> list[str]:
    """The Markdown table of the runs, one row each."""
    return _md_table(
        ["run", "seed", "steps", "test PSNR", "test SSIM", "test LPIPS", "train s", "train rays/s"],
        [
            [
                f"`{r.run.name}`",
                str(r.run.seed),
                str(r.steps) if r.steps is not None else "-",
                _cell(r.psnr, None, 2),
                _cell(r.ssim, None, 4),
                _cell(r.lpips, None, 4),
                _cell(r.train_seconds, None, 0),
                _cell(r.rays_per_sec, None, 0),
            ]
            for r in results
        ],
    )


def _paper_difference(plan: Plan, setting: tuple[str, ...]) -> float | None:
    """The paper's Table 2 PSNR difference to its complete model for a setting whose
    variant label names a Table 2 row, when the reference is the complete model."""
    names = [axis.name for axis in plan.axes]
    if "variant" not in names:
        return None
    label = setting[names.index("variant")]
    if label not in paper_figures.ABLATION_ROWS:
        return None
    table = paper_figures.PAPER["table2"]
    return table[label].psnr - table["complete"].psnr


def _md_comparisons(plan: Plan, summaries: Sequence[SettingSummary]) -> list[str]:
    """Each setting's difference to the reference (the plan's first setting) with its
    standard error over seeds, and where the label is a Table 2 row, the paper's."""
    comparisons = compare_to_reference(plan.axes, summaries)
    if not comparisons:
        return []
    names = [axis.name for axis in plan.axes]
    reference = ", ".join(f"{n}={v}" for n, v in zip(names, comparisons[0].reference,
                                                      strict=True))  # fmt: skip
    rows, borrowed = [], False
    for c in comparisons:
        paper = _paper_difference(plan, c.setting)
        psnr = c.differences[0]
        rows.append(
            [*c.setting]
            + [
                seed_noise.format_difference(d, digits)
                for d, digits in zip(c.differences, (2, 4, 4), strict=True)
            ]  # fmt: skip
            + ["-" if paper is None else f"{paper:+.2f}"]
            + ["-" if psnr is None else psnr.verdict(paper)]
        )
        borrowed = borrowed or any(d is not None and d.borrowed for d in c.differences)
    lines = ["", f"## Differences to the first setting ({reference})", ""]
    lines += _md_table(
        [*names, "Δ PSNR", "Δ SSIM", "Δ LPIPS", "Δ PSNR, the paper's Table 2", "PSNR"], rows
    )
    lines += [
        "",
        "A difference is the setting's mean minus the first setting's (with a scene axis, "
        "of the same scene) ± its standard error over seeds (sqrt(s²/n + s_ref²/n_ref)); "
        f"it counts as an ordering only beyond {seed_noise.RESOLVED_SIGMAS:g} of them.",
    ]
    if borrowed:
        lines += [
            "Marked *: one side has one seed; the other side's standard deviation stands in for it."
        ]
    return lines


def write_tables(
    plan: Plan, results: Sequence[RunResult], summaries: Sequence[SettingSummary], command: str
) -> list[pathlib.Path]:
    """Writes results.csv, results_summary.csv (and with a scene axis
    results_scene_mean.csv) and results.md; returns their paths.

    CSV numbers of metrics are written in full (repr) so two sweeps compare exactly.
    """
    axis_names = [axis.name for axis in plan.axes]
    runs_csv = plan.sweep_dir / "results.csv"
    _write_runs_csv(runs_csv, axis_names, results)
    summary_csv = plan.sweep_dir / "results_summary.csv"
    _write_summary_csv(summary_csv, axis_names, summaries)

    lines = _md_intro(plan, results, command)
    lines += _md_summary_table(axis_names, summaries)
    written = [runs_csv, summary_csv]
    means = mean_over_scenes(plan.axes, summaries)
    if means is not None:
        others = [name for name in axis_names if name != "scene"]
        means_csv = plan.sweep_dir / "results_scene_mean.csv"
        _write_scene_mean_csv(means_csv, others, means)
        written.append(means_csv)
        lines += ["", "## Mean over scenes (of each scene's mean over seeds)", ""]
        lines += _md_table(
            [*others, "scenes", "test PSNR", "test SSIM"],
            [
                [
                    *m.setting,
                    f"{m.num_finished}/{m.num_scenes}",
                    _cell(m.psnr_mean, None, 2),
                    _cell(m.ssim_mean, None, 4),
                ]
                for m in means
            ],
        )
    lines += _md_comparisons(plan, summaries)
    lines += ["", "## Runs", ""]
    lines += _md_runs_table(results)
    # Plots written before the tables (write_results does so) get linked.
    pngs = sorted(p.name for p in plan.sweep_dir.glob("psnr_vs_*.png"))
    if pngs:
        lines += ["", "## Plots", ""] + [f"![{name}]({name})" for name in pngs]
    report = plan.sweep_dir / "results.md"
    report.write_text("\n".join(lines) + "\n")
    return [*written, report]


def write_plots(plan: Plan, summaries: Sequence[SettingSummary]) -> list[pathlib.Path] | None:
    """PSNR against each axis, one line per setting of the other axes (None: no matplotlib).

    Error bars show the sample std over seeds where a point has two or more.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")  # Files only: no display needed.
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    written = []
    for k, axis in enumerate(plan.axes):
        others = [a for j, a in enumerate(plan.axes) if j != k]
        order = [p.label for p in axis.points]
        lines: dict[tuple[str, ...], list[tuple[float, float, float]]] = {}
        for s in summaries:
            if s.psnr_mean is None:
                continue
            x = float(s.setting[k]) if axis.numeric else float(order.index(s.setting[k]))
            key = s.setting[:k] + s.setting[k + 1 :]
            lines.setdefault(key, []).append((x, s.psnr_mean, s.psnr_std or 0.0))
        if not lines:
            continue
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for j, (key, points) in enumerate(lines.items()):
            points.sort()
            label = ", ".join(f"{a.name}={v}" for a, v in zip(others, key, strict=True))
            # Categories have no order to draw lines along; side by side, the error bars
            # of the lines stay apart.
            shift = 0.0 if axis.numeric else 0.08 * (j - (len(lines) - 1) / 2)
            ax.errorbar(
                [p[0] + shift for p in points],
                [p[1] for p in points],
                yerr=[p[2] for p in points],
                marker="o",
                linestyle="-" if axis.numeric else "none",
                capsize=3,
                label=label or None,
            )
        if axis.numeric:
            ax.set_xticks(sorted({p[0] for points in lines.values() for p in points}))
        else:
            ax.set_xticks(range(len(order)), order, rotation=30 if len(order) > 4 else 0)
        ax.set_xlabel(axis.name)
        ax.set_ylabel("test PSNR (dB)")
        ax.set_title(f"{plan.description['scene']}: test PSNR against {axis.name}")
        ax.grid(alpha=0.3)
        if len(lines) > 1:
            ax.legend(fontsize="small")
        fig.tight_layout()
        path = plan.sweep_dir / f"psnr_vs_{axis.name}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def write_results(plan: Plan, command: str) -> tuple[list[pathlib.Path], str | None]:
    """Writes the tables and plots; returns (paths written, a note when plots are missing)."""
    results = collect_results(plan)
    summaries = summarize(results)
    note = None
    plots = write_plots(plan, summaries)
    if plots is None:
        note = "matplotlib is not installed: wrote the tables only (pip install matplotlib)."
    tables = write_tables(plan, results, summaries, command)
    return tables + (plots or []), note
