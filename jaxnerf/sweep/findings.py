"""The paper's findings beyond Table 2: test PSNR against the points' frequencies L,
against the sample budget, and against training time, over seeds.

    python -m jaxnerf.sweep.findings --sweep_dir=runs/sweeps/findings_demo --out=docs/findings_demo

Reads the run folders of the --sweep_dir(s) (config.json, the newest
eval_test_<step>/metrics.json, metrics.jsonl). The complete model is the setting of the
runs the sweep labelled `complete` (experiments/sweeps/findings_*.flags). Then:

- the L axis: the settings that differ from it in num_freqs_xyz alone;
- the sample-budget axis: those that differ from it only in how many samples a ray
  gets (the occupancy sampler's march_steps, samples_per_ray, max_samples_per_ray,
  render_max_samples_per_ray; the hierarchical one's num_coarse_samples and
  num_fine_samples), placed by their evaluations per ray (the occupancy sampler: the
  mean the evaluation measured; the hierarchical: coarse + fine samples);
- time to quality: the validation view's PSNR (--val_every) against the training time
  of the attempt (metrics.jsonl's attempt_seconds) for the complete model and the
  no-PE row, each a mean over the seeds that trained in one attempt.

Writes findings.md (the axes as tables: mean ± std over seeds, the difference to the
complete model ± its standard error, jaxnerf/reports/seed_noise.py), findings.csv and,
with matplotlib, psnr_vs_L.png, psnr_vs_samples.png and time_to_quality.png.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import pathlib
import statistics
from collections.abc import Sequence
from typing import Any

from absl import app, flags

from jaxnerf.errors import ConfigError, run_main
from jaxnerf.reports import run_folders, sample_budgets, seed_noise

_TIMED_ROWS = {"complete": "complete model", "no_pe": "no positional encoding"}


@dataclasses.dataclass(frozen=True)
class Run:
    """One evaluated run folder."""

    path: pathlib.Path
    label: str | None
    seed: int
    setting: dict[str, Any]
    psnr: float
    ssim: float
    lpips: float | None
    samples_per_ray: float | None
    log: tuple[dict[str, Any], ...]


def read_runs(sweep_dirs: Sequence[str]) -> list[Run]:
    """The evaluated runs of the sweep folders. Raises ConfigError for a folder that is
    none or holds no runs."""
    runs = []
    for text in sweep_dirs:
        for path in run_folders.sweep_run_dirs(text):
            newest = run_folders.newest_test_metrics(path)
            if newest is None:
                continue
            metrics = newest[1]
            config = {
                **run_folders.config_defaults(),
                **json.loads((path / "config.json").read_text()),
            }
            setting = run_folders.run_setting(config)
            lpips = metrics.get("lpips")
            runs.append(
                Run(
                    path=path,
                    label=run_folders.variant_label(path),
                    seed=int(config["seed"]),
                    setting=setting,
                    psnr=float(metrics["psnr"]),
                    ssim=float(metrics["ssim"]),
                    lpips=float(lpips) if lpips is not None else None,
                    samples_per_ray=metrics.get("samples_per_ray"),
                    log=run_folders.log_rows(path),
                )
            )
    return runs


def _changed(setting: dict[str, Any], reference: dict[str, Any]) -> set[str]:
    return {k for k in setting if setting[k] != reference.get(k)}


def _groups(runs: Sequence[Run]) -> dict[str, list[Run]]:
    """Runs by setting (its JSON text, sorted keys)."""
    groups: dict[str, list[Run]] = {}
    for r in runs:
        groups.setdefault(json.dumps(r.setting, sort_keys=True), []).append(r)
    return groups


@dataclasses.dataclass(frozen=True)
class Point:
    """One setting of an axis: its x, its runs' spreads and its difference to the
    complete model's PSNR (None for the complete model itself)."""

    x: float
    name: str
    runs: tuple[Run, ...]
    psnr: seed_noise.Spread
    ssim: seed_noise.Spread
    lpips: seed_noise.Spread | None
    difference: seed_noise.Difference | None


def _point(x: float, name: str, group: Sequence[Run], reference: seed_noise.Spread | None):
    psnr = seed_noise.spread([r.psnr for r in group])
    lpips_values = [r.lpips for r in group]
    return Point(
        x,
        name,
        tuple(group),
        psnr,
        seed_noise.spread([r.ssim for r in group]),
        seed_noise.spread(lpips_values) if None not in lpips_values else None,
        None if reference is None else seed_noise.difference(psnr, reference),
    )


def _complete(runs: Sequence[Run]) -> list[Run]:
    complete = [r for r in runs if r.label == "complete"]
    if not complete:
        raise ConfigError(
            "No evaluated run is labelled complete (a sweep's --variant=complete:): the axes "
            "are read as changes of the complete model."
        )
    settings = {json.dumps(r.setting, sort_keys=True) for r in complete}
    if len(settings) > 1:
        raise ConfigError(
            f"The runs labelled complete have {len(settings)} settings; pass one sweep's."
        )
    return complete


def axes(runs: Sequence[Run]) -> dict[str, list[Point]]:
    """{'L': points, 'samples': points}, each sorted by x, the complete model among them."""
    complete = _complete(runs)
    reference_setting = complete[0].setting
    reference = seed_noise.spread([r.psnr for r in complete])
    budget = sample_budgets.budget_of(reference_setting["sampler"])
    sample_fields = budget.fields
    out: dict[str, list[Point]] = {"L": [], "samples": []}
    for group in _groups(runs).values():
        changed = _changed(group[0].setting, reference_setting)
        is_complete = not changed
        if is_complete or changed == {"num_freqs_xyz"}:
            x = group[0].setting["num_freqs_xyz"]
            out["L"].append(_point(x, f"L={x}", group, None if is_complete else reference))
        if is_complete or (changed and changed <= sample_fields):
            measured = [r.samples_per_ray for r in group if r.samples_per_ray is not None]
            x, name = budget.point(
                group[0].setting, statistics.fmean(measured) if measured else None
            )
            out["samples"].append(_point(x, name, group, None if is_complete else reference))
    return {name: sorted(points, key=lambda p: p.x) for name, points in out.items()}


def time_to_quality(runs: Sequence[Run]) -> dict[str, list[tuple[float, float, float, int]]]:
    """{row label: [(mean seconds, mean val PSNR, its std, seeds)] per validation step},
    for the complete model and no-PE runs that trained in one attempt."""
    out = {}
    for label in _TIMED_ROWS:
        curves = []
        for r in (r for r in runs if r.label == label):
            seconds = {row["step"]: row["attempt_seconds"] for row in r.log
                       if "attempt_seconds" in row}  # fmt: skip
            times = list(seconds.values())
            if not times or any(b < a for a, b in zip(times, times[1:], strict=False)):
                continue  # Not timed, or resumed (each attempt restarts its clock).
            curve = {row["step"]: (seconds[row["step"]], row["val_psnr"]) for row in r.log
                     if "val_psnr" in row and row["step"] in seconds}  # fmt: skip
            curves.append(curve)
        steps = sorted(set.intersection(*(set(c) for c in curves))) if curves else []
        points = []
        for step in steps:
            psnr = [c[step][1] for c in curves]
            std = statistics.stdev(psnr) if len(psnr) > 1 else 0.0
            points.append(
                (
                    statistics.fmean(c[step][0] for c in curves),
                    statistics.fmean(psnr),
                    std,
                    len(curves),
                )  # fmt: skip
            )
        if points:
            out[label] = points
    return out


def _md_axis(title: str, points: Sequence[Point], x_name: str) -> list[str]:
    header = [x_name, "setting", "seeds", "PSNR↑", "SSIM↑", "LPIPS↓", "Δ PSNR to complete",
              "ordering"]  # fmt: skip
    lines = [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for p in points:
        d = p.difference
        cells = [
            f"{p.x:g}" if float(p.x).is_integer() else f"{p.x:.2f}",
            p.name if d is not None else f"{p.name} (complete model)",
            ",".join(str(r.seed) for r in sorted(p.runs, key=lambda r: r.seed)),
            seed_noise.format_spread(p.psnr, 2),
            seed_noise.format_spread(p.ssim, 3),
            seed_noise.format_spread(p.lpips, 3),
            seed_noise.format_difference(d, 2),
            "-" if d is None else d.verdict(),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""]


def _plot_axis(path: pathlib.Path, points: Sequence[Point], x_label: str, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.errorbar([p.x for p in points], [p.psnr.mean for p in points],
                yerr=[p.psnr.std or 0.0 for p in points], marker="o", capsize=3)  # fmt: skip
    for p in points:
        if p.difference is None:
            ax.annotate("complete", (p.x, p.psnr.mean), textcoords="offset points",
                        xytext=(4, -12), fontsize="small")  # fmt: skip
    ax.set_xlabel(x_label)
    ax.set_ylabel("test PSNR (dB), mean ± std over seeds")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _plot_time(path: pathlib.Path, curves: dict, title: str) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for label, points in curves.items():
        ax.errorbar([p[0] for p in points], [p[1] for p in points],
                    yerr=[p[2] for p in points], capsize=2,
                    label=f"{_TIMED_ROWS[label]} ({_count(points[0][3], 'seed')})")  # fmt: skip
    ax.set_xlabel("training time (s), compilation included, validation renders excluded")
    ax.set_ylabel("validation view PSNR (dB)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(runs: Sequence[Run], out: pathlib.Path, title: str) -> list[pathlib.Path]:
    """Writes findings.md, findings.csv and the plots; returns their paths."""
    found = axes(runs)
    curves = time_to_quality(runs)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}: PSNR against L, the sample budget and time", ""]
    lines += _md_axis("Test PSNR against the points' frequencies L", found["L"], "L")
    lines += _md_axis("Test PSNR against the sample budget", found["samples"],
                      "evaluations per ray")  # fmt: skip
    if curves:
        lines += ["## Time to quality", "", "| row | seeds | seconds | val PSNR |",
                  "|---|---|---|---|"]  # fmt: skip
        for label, points in curves.items():
            for seconds, psnr, std, n in points[:: max(1, len(points) // 5)] + points[-1:]:
                value = f"{psnr:.2f} ± {std:.2f}" if n > 1 else f"{psnr:.2f}"
                lines.append(f"| {_TIMED_ROWS[label]} | {n} | {seconds:.0f} | {value} |")
        lines.append("")
    lines += [
        "A figure is the mean ± the sample standard deviation over the seeds listed; Δ is "
        "the setting's mean minus the complete model's ± its standard error "
        f"(jaxnerf/reports/seed_noise.py): an ordering only beyond {seed_noise.RESOLVED_SIGMAS:g} "
        "of them; marked *: one seed, the complete model's spread standing in.",
    ]
    written = [out / "findings.md", out / "findings.csv"]
    with open(written[1], "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["axis", "x", "setting", "seeds", "psnr_mean", "psnr_std", "ssim_mean",
                         "lpips_mean", "psnr_diff", "psnr_diff_sigma"])  # fmt: skip
        for axis, points in found.items():
            for p in points:
                d = p.difference
                values = [p.psnr.mean, p.psnr.std, p.ssim.mean, p.lpips and p.lpips.mean,
                          d and d.value, d and d.sigma]  # fmt: skip
                writer.writerow([axis, repr(float(p.x)), p.name, len(p.runs)]
                                + ["" if v is None else repr(v) for v in values])  # fmt: skip
    try:
        import matplotlib

        matplotlib.use("Agg")
    except ImportError:
        lines += ["", "(No plots: matplotlib is not installed.)"]
    else:
        plots = {
            "psnr_vs_L.png": (found["L"], "points' frequencies L"),
            "psnr_vs_samples.png": (found["samples"], "network evaluations per ray"),
        }
        for name, (points, x_label) in plots.items():
            if len(points) > 1:
                _plot_axis(out / name, points, x_label, f"{title}: test PSNR against {x_label}")
                written.append(out / name)
                lines += ["", f"![{name}]({name})"]
        if curves:
            _plot_time(out / "time_to_quality.png", curves, f"{title}: PSNR against time")
            written.append(out / "time_to_quality.png")
            lines += ["", "![time_to_quality.png](time_to_quality.png)"]
    written[0].write_text("\n".join(lines) + "\n")
    return written


def define_flags() -> None:
    flags.DEFINE_list("sweep_dir", [], "Sweep folder(s): their run folders are read.")
    flags.DEFINE_string("out", "", "Where the report goes (default: the one --sweep_dir).")
    flags.DEFINE_string("title", "", "The report's title (default: the first folder's name).")


def main(argv: list[str]) -> None:
    FLAGS = flags.FLAGS
    if not FLAGS.sweep_dir:
        raise ConfigError("Give --sweep_dir=DIR (a sweep's folder).")
    if not FLAGS.out and len(FLAGS.sweep_dir) != 1:
        raise ConfigError("Give --out=DIR: where to write the report.")
    runs = read_runs(FLAGS.sweep_dir)
    title = FLAGS.title or pathlib.Path(FLAGS.sweep_dir[0]).name
    written = write_report(runs, pathlib.Path(FLAGS.out or FLAGS.sweep_dir[0]), title)
    print(f"Read {len(runs)} evaluated runs; wrote {', '.join(map(str, written))}")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
