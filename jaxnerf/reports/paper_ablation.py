"""Table 2 on any scene and sampler as differences to the complete model: each row's
figures over seeds, its difference with its standard error, the paper's difference and
the verdict, as Markdown and CSV."""

from __future__ import annotations

import csv
import dataclasses
import pathlib
from collections.abc import Sequence

from jaxnerf.reports import run_folders, seed_noise
from jaxnerf.reports.paper_figures import ABLATION_ROWS, DIGITS, PAPER, SCENES
from jaxnerf.reports.paper_runs import RunRecord, cell_figures, scene_key


@dataclasses.dataclass(frozen=True)
class AblationRow:
    """One Table 2 row on one scene: its seeds' spread and its difference to the
    complete model's, per metric (PSNR, SSIM, LPIPS; None where not measured), and the
    paper's difference (None where it gives none)."""

    row: str
    seeds: tuple[int, ...]
    spreads: tuple[seed_noise.Spread | None, ...]
    differences: tuple[seed_noise.Difference | None, ...]
    paper: tuple[float | None, ...]


@dataclasses.dataclass(frozen=True)
class AblationTable:
    """Table 2 on one scene, sampler and encoding, as differences to its complete model."""

    dataset: str
    scene: str
    sampler: str
    paper_source: str
    rows: tuple[AblationRow, ...]
    lpips_backbones: tuple[str, ...]
    encoding: str = "positional"

    @property
    def setting(self) -> str:
        """How titles name the sampler (and an encoding other than the paper's)."""
        if self.encoding == "positional":
            return f"{self.sampler} sampler"
        return f"{self.sampler} sampler, {self.encoding} encoding"


def _paper_differences(dataset: str, scene: str | None, row: str) -> tuple[str, tuple]:
    """(where the paper's figures come from, its row-minus-complete per metric)."""
    if dataset == "blender" and scene is not None:
        table, complete = PAPER["table6"][row][scene], PAPER["table6"]["complete"][scene]
        source = f"its Table 6 ({SCENES['blender'][scene]})"
    else:
        table, complete = PAPER["table2"][row], PAPER["table2"]["complete"]
        source = "its Table 2 (the mean over the 8 Realistic Synthetic scenes)"
    return source, tuple(a - b for a, b in zip(table, complete, strict=True))


def _metric_spreads(runs: Sequence[RunRecord]) -> tuple[seed_noise.Spread | None, ...]:
    lpips_values = [r.metrics.lpips for r in runs]
    return (
        seed_noise.spread([r.metrics.psnr for r in runs]),
        seed_noise.spread([r.metrics.ssim for r in runs]),
        seed_noise.spread(lpips_values) if None not in lpips_values else None,
    )


def ablation_tables(records: Sequence[RunRecord]) -> list[AblationTable]:
    """Table 2 as differences to the complete model, for every scene (the paper's or
    not, e.g. the built-in scene) and sampler with evaluated complete-model runs and at
    least one other row. A row's runs must share one setting (ConfigError otherwise)."""
    groups: dict[tuple[str, str, str, str], dict[str, list[RunRecord]]] = {}
    for r in records:
        if r.row is None or r.metrics is None:
            continue
        c = {**run_folders.config_defaults(), **r.config}
        key = (r.dataset, pathlib.Path(c["data_dir"]).name, c["sampler"], c["encoding"])
        groups.setdefault(key, {}).setdefault(r.row, []).append(r)
    tables = []
    for (dataset, folder, sampler, encoding), by_row in groups.items():
        if "complete" not in by_row or len(by_row) < 2:
            continue
        scene = scene_key(dataset, folder)
        reference = _metric_spreads(by_row["complete"])
        rows = []
        for row in ABLATION_ROWS:
            runs = by_row.get(row)
            if not runs:
                continue
            where = f"{ABLATION_ROWS[row]} on {folder} ({sampler}, {encoding})"
            cell_figures(runs, where)  # One setting.
            spreads = _metric_spreads(runs)
            differences = tuple(
                None if row == "complete" or a is None or b is None
                else seed_noise.difference(a, b)
                for a, b in zip(spreads, reference, strict=True)
            )  # fmt: skip
            source, paper = _paper_differences(dataset, scene, row)
            rows.append(
                AblationRow(row, tuple(sorted(r.seed for r in runs)), spreads, differences, paper)
            )
        backbones = sorted({r.lpips_backbone for rs in by_row.values() for r in rs
                            if r.lpips_backbone})  # fmt: skip
        tables.append(
            AblationTable(dataset, folder, sampler, source, tuple(rows), tuple(backbones), encoding)
        )
    return tables


_LPIPS_NAMES = {"alex": "AlexNet", "vgg": "VGG16"}


def ablation_markdown(table: AblationTable) -> list[str]:
    """The table as Markdown: each row's figures over seeds, its difference to the
    complete model with its standard error, the paper's difference and the verdict."""
    header = ["setting", "seeds", "PSNR↑", "SSIM↑", "LPIPS↓", "ΔPSNR ours", "ΔPSNR paper",
              "ours vs the paper (PSNR)", "ΔSSIM ours", "ΔSSIM paper", "ΔLPIPS ours",
              "ΔLPIPS paper"]  # fmt: skip
    lines = [
        f"## Table 2 on {table.scene} ({table.setting}): differences to the complete model",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    borrowed = False
    for r in table.rows:
        digits = list(DIGITS.values())
        cells = [ABLATION_ROWS[r.row], ",".join(map(str, r.seeds))]
        cells += [seed_noise.format_spread(s, d) for s, d in zip(r.spreads, digits, strict=True)]
        psnr = r.differences[0]
        verdict = "-" if psnr is None else psnr.verdict(r.paper[0])
        for i, (d, p) in enumerate(zip(r.differences, r.paper, strict=True)):
            paper_cell = "-" if r.row == "complete" else f"{p:+.{digits[i]}f}"
            cells += [seed_noise.format_difference(d, digits[i]), paper_cell]
            if i == 0:
                cells.append(verdict)
        borrowed = borrowed or any(d is not None and d.borrowed for d in r.differences)
        lines.append("| " + " | ".join(cells) + " |")
    lpips_text = ", ".join(_LPIPS_NAMES.get(b, b) for b in table.lpips_backbones) or "none"
    notes = [
        "",
        "A figure is the mean ± the sample standard deviation over the seeds listed; a "
        "difference is the row's mean minus the complete model's ± its standard error "
        "(sqrt(s²/n + s_complete²/n_complete)). A difference counts as an ordering only "
        f"beyond {seed_noise.RESOLVED_SIGMAS:g} standard errors; then the verdict says "
        f"whether it has the paper's sign. The paper's differences: {table.paper_source}. "
        f"LPIPS backbone: {lpips_text} (the paper does not name the one behind its "
        "LPIPS column; AlexNet is lpips' default).",
    ]
    if borrowed:
        notes += [
            "",
            "Marked *: one seed, so the row has no spread of its own and the complete "
            "model's standard deviation on this scene stands in for it.",
        ]
    return lines + notes + [""]


def write_ablation_csv(path: pathlib.Path, tables: Sequence[AblationTable]) -> None:
    """ablation_differences.csv: one line per row and scene, numbers in full."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        header = ["dataset", "scene", "sampler", "encoding", "row", "seeds"]
        for m in DIGITS:
            header += [f"{m}_mean", f"{m}_std", f"{m}_diff", f"{m}_diff_sigma", f"{m}_paper_diff"]
        writer.writerow(header + ["psnr_verdict"])
        for t in tables:
            for r in t.rows:
                line = [t.dataset, t.scene, t.sampler, t.encoding, r.row]
                line.append(" ".join(map(str, r.seeds)))
                for s, d, p in zip(r.spreads, r.differences, r.paper, strict=True):
                    values = (s and s.mean, s and s.std, d and d.value, d and d.sigma, p)
                    line += ["" if v is None else repr(v) for v in values]
                psnr = r.differences[0]
                writer.writerow(line + ["" if psnr is None else psnr.verdict(r.paper[0])])
