"""The NeRF paper's tables with our runs beside them: Table 1, the supplement's per-scene
Tables 3-5, and the ablations of Table 2 (per scene: Table 6).

    python -m jaxnerf.sweep.paper_table --sweep_dir=runs/sweeps/paper_blender
    python -m jaxnerf.sweep.paper_table \\
        --sweep_dir=runs/sweeps/paper_cpu_blender,runs/sweeps/paper_cpu_llff \\
        --out=runs/paper_cpu
    python -m jaxnerf.sweep.paper_table --runs=runs/lego_cpu,runs/fern_cpu --out=runs/paper_cpu

Reads run folders (each holds config.json; its newest eval_test_<step>/metrics.json has
"psnr", "ssim" and, when computed, "lpips" at the top level): the folders of the
--sweep_dir(s) that hold a config.json, or the --runs. Writes paper_tables.md and
table1.csv, tables_per_scene.csv and table2.csv into --out (default: the one
--sweep_dir), each with the paper's published figure, ours, and ours minus the paper's.

Which run fills which cell, by its config.json (fields absent there take Config's
defaults), for the hierarchical sampler and positional encoding only (occupancy and
hash-encoded runs are no paper setting; labelled by a sweep's --variant, they fill Table
2 as differences on their own sampler and encoding):
  - the dataset: --dataset (deepvoxels: Diffuse Synthetic 360, blender: Realistic
    Synthetic 360, llff: Real Forward-Facing); the scene: the folder name of
    --data_dir (DeepVoxels' armchair, greek, cube, vase are the paper's Chair,
    Pedestal, Cube, Vase; chair and pedestal are taken too);
  - the Table 2 row (ABLATION_ROWS): positional encoding on when num_freqs_xyz > 0,
    view dependence is use_viewdirs, hierarchical sampling num_fine_samples > 0, the
    images num_train_images (0: all), L num_freqs_xyz. The complete model (L = 10, all
    images, all three on) fills Table 1 and the per-scene tables too.
A cell is the mean over its runs (seeds); a dataset's mean is over its scenes, each
counted once. Runs that fill one cell must differ only in the seed (and where their
files are) and be evaluated on as many test views, or the table would mix settings: the
tool stops and names them. Cells with
no run show "-", and a mean over some of a dataset's scenes shows no difference to the
paper's mean over all of them (the per-scene tables compare scene by scene). LPIPS shows
"not computed" unless every run of the cell has it.

The paper's figures are in jaxnerf/reports/paper_figures.py, transcribed from
Mildenhall et al., "NeRF: Representing Scenes as Neural Radiance Fields for View
Synthesis", ECCV 2020 (arXiv:2003.08934v2): Table 1, Table 2, and the supplement's
Tables 3-6.
"""

from __future__ import annotations

import csv
import dataclasses
import pathlib
from collections.abc import Sequence
from typing import Any

from absl import app, flags

from jaxnerf.errors import ConfigError, run_main
from jaxnerf.reports import run_folders, sample_budgets
from jaxnerf.reports.paper_ablation import ablation_markdown, ablation_tables, write_ablation_csv
from jaxnerf.reports.paper_figures import (
    ABLATION_ROWS,
    DATASETS,
    DIGITS,
    PAPER,
    SCENES,
    SOURCE,
    Figures,
)
from jaxnerf.reports.paper_runs import RunRecord, find_runs, mean_over_scenes, scene_cells

_METRIC_NAMES = {"psnr": "PSNR↑", "ssim": "SSIM↑", "lpips": "LPIPS↓"}


@dataclasses.dataclass(frozen=True)
class Table:
    """One table: its key columns, then paper / ours / difference for each metric.

    rows: each the key cells (text), then paper, ours and difference per metric
      (float; None: missing; a str such as "not computed" where ours has no value).
    """

    name: str
    title: str
    keys: tuple[str, ...]
    rows: tuple[tuple[Any, ...], ...]
    notes: tuple[str, ...] = ()

    @property
    def header(self) -> list[str]:
        parts = ("paper", "ours", "ours − paper")
        return [*self.keys, *(f"{_METRIC_NAMES[m]} {part}" for m in DIGITS for part in parts)]

    @property
    def digits(self) -> list[int | None]:
        return [None] * len(self.keys) + [d for d in DIGITS.values() for _ in range(3)]


def _metric_cells(paper: Figures | None, ours: Figures | None, compare: bool) -> list[Any]:
    """paper, ours, ours - paper for each metric; no difference unless `compare`."""
    cells: list[Any] = []
    for i in range(len(DIGITS)):
        published = None if paper is None else paper[i]
        mine: Any = None if ours is None else ours[i]
        if ours is not None and mine is None:
            mine = "not computed"
        both = isinstance(mine, float) and published is not None and compare
        cells += [published, mine, mine - published if both else None]
    return cells


def _count(found: int, total: int) -> str:
    return f"{found} of {total}"


def table1(records: Sequence[RunRecord]) -> Table:
    """Table 1: per dataset, the mean over its scenes of the complete model."""
    cells = scene_cells(records, "complete")
    rows = []
    for dataset, (name, _) in DATASETS.items():
        mine = [cells[(dataset, s)] for s in SCENES[dataset] if (dataset, s) in cells]
        ours = mean_over_scenes(mine) if mine else None
        total = len(SCENES[dataset])
        rows.append(
            (name, dataset, _count(len(mine), total))
            + tuple(_metric_cells(PAPER["table1"][dataset], ours, len(mine) == total))
        )
    notes = (
        "Ours: the complete model (Table 2's row 9), each scene's mean over its runs, then "
        "the mean over the scenes; the paper's figure is the mean over all the dataset's "
        "scenes, so the difference is given only when ours covers them all (the per-scene "
        "tables compare scene by scene).",
    )
    title = "Table 1: mean over each dataset's scenes"
    return Table("table1", title, ("dataset", "--dataset", "scenes"), tuple(rows), notes)


def scene_tables(records: Sequence[RunRecord]) -> list[Table]:
    """Tables 3-5 of the supplement, for each dataset with a complete-model run."""
    cells = scene_cells(records, "complete")
    counts = _run_counts(records, "complete")
    tables = []
    for dataset, (name, source) in DATASETS.items():
        if not any(d == dataset for d, _ in cells):
            continue
        rows = tuple(
            (label, scene, str(counts.get((dataset, scene), 0)))
            + tuple(
                _metric_cells(PAPER["scenes"][dataset][scene], cells.get((dataset, scene)), True)
            )
            for scene, label in SCENES[dataset].items()
        )
        title = f"{name} per scene (the paper's {source})"
        tables.append(Table("tables_per_scene", title, ("scene", "folder", "runs"), rows))
    return tables


def _run_counts(records: Sequence[RunRecord], row: str) -> dict[tuple[str, str], int]:
    counts: dict[tuple[str, str], int] = {}
    for r in records:
        if r.row == row and r.scene is not None and r.metrics is not None:
            counts[(r.dataset, r.scene)] = counts.get((r.dataset, r.scene), 0) + 1
    return counts


def table2(records: Sequence[RunRecord]) -> list[Table]:
    """Table 2 for each Realistic Synthetic scene with an ablation run (against Table 6's
    figures for that scene), then the mean over those scenes (against Table 2's)."""
    by_row = {row: scene_cells(records, row) for row in ABLATION_ROWS}
    scenes = [
        s
        for s in SCENES["blender"]
        if any(("blender", s) in by_row[row] for row in ABLATION_ROWS if row != "complete")
    ]
    if not scenes:
        return []
    tables = []
    counts = {row: _run_counts(records, row) for row in ABLATION_ROWS}
    for scene in scenes:
        key = ("blender", scene)
        rows = tuple(
            (label, row, str(counts[row].get(key, 0)))
            + tuple(_metric_cells(PAPER["table6"][row][scene], by_row[row].get(key), True))
            for row, label in ABLATION_ROWS.items()
        )
        title = f"Table 2 on {SCENES['blender'][scene]} (the paper's figures: its Table 6)"
        tables.append(Table("table2", title, ("setting", "row", "runs"), rows))
    total = len(SCENES["blender"])
    rows = []
    for row, label in ABLATION_ROWS.items():
        keys = [("blender", s) for s in SCENES["blender"]]
        mine = [by_row[row][k] for k in keys if k in by_row[row]]
        ours = mean_over_scenes(mine) if mine else None
        rows.append(
            (label, row, _count(len(mine), total))
            + tuple(_metric_cells(PAPER["table2"][row], ours, len(mine) == total))
        )
    notes = (
        "The paper's Table 2 is the mean over the 8 Realistic Synthetic scenes; the "
        "difference is given only where ours covers all 8 (the tables above compare "
        "scene by scene, with the paper's Table 6).",
    )
    title = "Table 2: mean over the Realistic Synthetic scenes"
    tables.append(Table("table2", title, ("setting", "row", "scenes"), tuple(rows), notes))
    return tables


def _is_difference(table: Table, column: int) -> bool:
    return column >= len(table.keys) and (column - len(table.keys)) % 3 == 2


def _md_cell(value: Any, digits: int | None, signed: bool) -> str:
    if value is None:
        return "-"
    if isinstance(value, str) or digits is None:
        return str(value)
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def table_markdown(table: Table) -> list[str]:
    """The table as Markdown lines: a heading, the table, its notes."""
    lines = [f"## {table.title}", "", "| " + " | ".join(table.header) + " |"]
    lines.append("|" + "---|" * len(table.header))
    for row in table.rows:
        cells = [
            _md_cell(value, digits, _is_difference(table, i))
            for i, (value, digits) in enumerate(zip(row, table.digits, strict=True))
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""] + [note for note in table.notes] + ([""] if table.notes else [])


def write_csv(path: pathlib.Path, tables: Sequence[Table]) -> None:
    """The tables (of one kind: one header) as CSV, a "table" column first; numbers in
    full, missing cells empty."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["table", *tables[0].header])
        for table in tables:
            for row in table.rows:
                writer.writerow(
                    [table.title]
                    + ["" if v is None else repr(v) if isinstance(v, float) else v for v in row]
                )


def _describe(r: RunRecord) -> list[str]:
    """A run's line in the list of runs: what it is and what it measured."""
    c = {**run_folders.config_defaults(), **r.config}
    network = f"{c['net_depth']}x{c['net_width']}"
    if c["encoding"] == "hash":  # Instant-NGP's small MLPs; the net_* flags are unused.
        network = (
            f"hash {c['hash_levels']}x{c['hash_features_per_level']}, "
            f"2^{c['hash_log2_table_size']} rows, {c['hash_coarsest_resolution']}-"
            f"{c['hash_finest_resolution']} cells"
        )
    samples = sample_budgets.budget_of(c["sampler"]).text(c)
    metrics = (
        ["-", "-", "-"]
        if r.metrics is None
        else [
            f"{r.metrics.psnr:.2f}",
            f"{r.metrics.ssim:.3f}",
            "not computed" if r.metrics.lpips is None else f"{r.metrics.lpips:.3f}",
        ]
    )
    where = "-" if r.row is None else ABLATION_ROWS[r.row]
    return [
        f"`{r.path.name}`",
        r.dataset,
        pathlib.Path(c["data_dir"]).name or "-",
        where,
        "-" if r.step is None else str(r.step),
        "-" if r.num_images is None else str(r.num_images),
        str(c["factor"]),
        network,
        samples,
        str(c["batch_size"]),
        *metrics,
    ]


def runs_markdown(records: Sequence[RunRecord]) -> list[str]:
    """The runs read, what each is, and why a run is in no table."""
    header = ["run", "--dataset", "scene", "Table 2 row", "step", "test views", "factor"]
    header += ["network", "samples", "batch", "PSNR", "SSIM", "LPIPS"]
    lines = ["## Runs", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_describe(r)) + " |" for r in records]
    unused = []
    for r in records:
        if r.metrics is None:
            unused.append(f"- `{r.path}`: not evaluated (no eval_test_*/metrics.json).")
        elif r.scene is None and r.row is None:
            unused.append(
                f"- `{r.path}`: its scene is none of the paper's {r.dataset} scenes and its "
                "setting no Table 2 row."
            )
        elif r.row is None:
            unused.append(f"- `{r.path}`: its setting is none of the paper's (Table 2 rows).")
    if unused:
        lines += ["", "In no table:", "", *unused]
    return lines


def write_report(records: Sequence[RunRecord], out: pathlib.Path) -> list[pathlib.Path]:
    """Writes paper_tables.md and the CSVs of its tables into `out`; returns their paths."""
    t1, scenes, t2 = table1(records), scene_tables(records), table2(records)
    lines = [
        "# The NeRF paper's tables beside ours",
        "",
        f"The paper's figures: {SOURCE}; Table 1, Table 2 and the supplement's Tables 3-6 "
        "(transcribed in jaxnerf/reports/paper_figures.py). Ours: the runs listed at the end. "
        '"-": no figure (no run, or nothing to compare).',
        "",
    ]
    for table in [t1, *scenes, *t2]:
        lines += table_markdown(table)
    ablations = ablation_tables(records)
    for table in ablations:
        lines += ablation_markdown(table)
    lines += runs_markdown(records)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "paper_tables.md"]
    written[0].write_text("\n".join(lines) + "\n")
    for name, tables in [("table1", [t1]), ("tables_per_scene", scenes), ("table2", t2)]:
        if tables:
            write_csv(out / f"{name}.csv", tables)
            written.append(out / f"{name}.csv")
    if ablations:
        write_ablation_csv(out / "ablation_differences.csv", ablations)
        written.append(out / "ablation_differences.csv")
    return written


def define_flags() -> None:
    flags.DEFINE_string(
        "sweep_dir", "", "Sweep folder(s), comma-separated: their run folders are read."
    )
    flags.DEFINE_list("runs", [], "Run folders (train_dir), comma-separated.")
    flags.DEFINE_string("out", "", "Where the tables go (default: the one --sweep_dir).")


def main(argv: list[str]) -> None:
    FLAGS = flags.FLAGS
    sweep_dirs = [p for p in FLAGS.sweep_dir.split(",") if p.strip()]
    if not sweep_dirs and not FLAGS.runs:
        raise ConfigError("Give --sweep_dir=DIR (a sweep's folder) or --runs=RUN1,RUN2.")
    if not FLAGS.out and len(sweep_dirs) != 1:
        raise ConfigError("Give --out=DIR: where to write the tables.")
    out = pathlib.Path(FLAGS.out or sweep_dirs[0])
    records = find_runs(sweep_dirs, run_folders.folder_list(FLAGS.runs))
    written = write_report(records, out)
    evaluated = sum(r.metrics is not None for r in records)
    names = ", ".join(str(p) for p in written)
    print(f"Read {len(records)} runs ({evaluated} evaluated); wrote {names}")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
