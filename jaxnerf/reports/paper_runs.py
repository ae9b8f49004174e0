"""The runs behind the paper's tables: each run folder read into a record (its dataset,
scene, Table 2 row, seed, test metrics), and the records of one cell into its figures."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import statistics
from collections.abc import Sequence
from typing import Any

from jaxnerf.errors import ConfigError
from jaxnerf.reports import run_folders, sample_budgets
from jaxnerf.reports.paper_figures import _SCENE_ALIASES, ABLATION_ROWS, SCENES, Figures


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """One run folder as the tables see it.

    scene: the paper's key of its scene (SCENES), or None for a scene not in the paper.
    row: its Table 2 row (ABLATION_ROWS), or None for a setting not in the paper.
    metrics: its newest test metrics (None: not evaluated); num_images: how many views.
    """

    path: pathlib.Path
    config: dict[str, Any]
    dataset: str
    scene: str | None
    row: str | None
    step: int | None
    metrics: Figures | None
    num_images: int | None
    seed: int = 0
    lpips_backbone: str | None = None


def ablation_row(config: dict[str, Any]) -> str | None:
    """The Table 2 row of a run's config (a dict as in config.json), or None."""
    c = {**run_folders.config_defaults(), **config}
    # The paper's rows are of its sampler and its encodings (a hash-encoded run is none).
    encodings = (c["encoding"], c["viewdir_encoding"])
    paper_sampler = sample_budgets.budget_of(c["sampler"]).in_the_paper
    if not paper_sampler or encodings != ("positional", "positional"):
        return None
    pe, vd, h = c["num_freqs_xyz"] > 0, c["use_viewdirs"], c["num_fine_samples"] > 0
    images, freqs = c.get("num_train_images", 0), c["num_freqs_xyz"]
    # 100 is all of a Realistic Synthetic scene's training views.
    all_images = images == 0 or (c["dataset"] == "blender" and images == 100)
    if not all_images:
        row = f"images_{images}" if (pe, vd, h, freqs) == (True, True, True, 10) else None
        return row if row in ABLATION_ROWS else None
    if not pe:
        return {(False, False): "no_pe_vd_h", (True, True): "no_pe"}.get((vd, h))
    if not (vd and h):
        return {(False, True): "no_vd", (True, False): "no_h"}.get((vd, h)) if freqs == 10 else None
    return {5: "L5", 10: "complete", 15: "L15"}.get(freqs)


def scene_key(dataset: str, data_dir: str) -> str | None:
    """The paper's key of the scene in data_dir (its folder name), or None."""
    name = pathlib.Path(data_dir).name.lower()
    name = _SCENE_ALIASES.get(dataset, {}).get(name, name)
    return name if name in SCENES.get(dataset, {}) else None


def read_run(run_dir: pathlib.Path) -> RunRecord:
    """The run folder's config and newest test metrics. Raises ConfigError for a folder
    without a readable config.json."""
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except OSError:
        raise ConfigError(f"{run_dir} holds no config.json: pass jaxnerf run folders.") from None
    except ValueError as e:
        raise ConfigError(f"{run_dir / 'config.json'} is not valid JSON ({e}).") from None
    if not isinstance(config, dict):
        raise ConfigError(f"{run_dir / 'config.json'} is not a JSON object.")
    dataset = config.get("dataset", "blender")
    newest = run_folders.newest_test_metrics(run_dir)
    metrics = num_images = step = lpips_backbone = None
    if newest:
        step, found = newest
        lpips = found.get("lpips")
        lpips = lpips if run_folders.is_finite_number(lpips) else None
        metrics = Figures(found["psnr"], found["ssim"], lpips)
        num_images = found.get("num_images", len(found.get("images", [])) or None)
        weights = found.get("lpips_weights")
        if metrics.lpips is not None:
            backbone = weights.get("backbone") if isinstance(weights, dict) else None
            lpips_backbone = backbone or "unrecorded"
    label = run_folders.variant_label(run_dir)
    return RunRecord(
        path=run_dir,
        config=config,
        dataset=dataset,
        scene=scene_key(dataset, config.get("data_dir", "")),
        row=label if label in ABLATION_ROWS else ablation_row(config),
        step=step,
        metrics=metrics,
        num_images=num_images,
        seed=int(config.get("seed", 0)),
        lpips_backbone=lpips_backbone,
    )


def find_runs(sweep_dirs: Sequence[str], runs: Sequence[str]) -> list[RunRecord]:
    """The runs of the --sweep_dir folders (their subfolders holding a config.json, by
    name) and the --runs folders, each once."""
    paths: list[pathlib.Path] = []
    for text in sweep_dirs:
        paths += run_folders.sweep_run_dirs(text)
    paths += [pathlib.Path(text).expanduser() for text in runs]
    unique: dict[pathlib.Path, pathlib.Path] = {}
    for path in paths:  # Each run once, named as the flags name it (the report shows it).
        unique.setdefault(path.resolve(), path)
    return [read_run(path) for path in unique.values()]


def cell_figures(runs: Sequence[RunRecord], what: str) -> Figures | None:
    """The mean of a cell's evaluated runs (None: none). Raises ConfigError when they
    differ in more than the seed and where their files are."""
    done = [r for r in runs if r.metrics is not None]
    if not done:
        return None
    first = run_folders.run_setting(done[0].config)
    for other in done[1:]:
        setting = run_folders.run_setting(other.config)
        differing = sorted(k for k in first | setting if first.get(k) != setting.get(k))
        if other.num_images != done[0].num_images:
            differing.append("the number of test views evaluated")
        if differing:
            raise ConfigError(
                f"{done[0].path} and {other.path} both fill {what} but differ in "
                f"{', '.join(differing)}: a cell is the mean over seeds of one setting; "
                "pass the runs of one setting (--runs or another --sweep_dir)."
            )
    lpips = [r.metrics.lpips for r in done]
    return Figures(
        statistics.fmean(r.metrics.psnr for r in done),
        statistics.fmean(r.metrics.ssim for r in done),
        statistics.fmean(lpips) if None not in lpips else None,
    )


def mean_over_scenes(cells: Sequence[Figures]) -> Figures:
    lpips = [c.lpips for c in cells]
    return Figures(
        statistics.fmean(c.psnr for c in cells),
        statistics.fmean(c.ssim for c in cells),
        statistics.fmean(lpips) if None not in lpips else None,
    )


def scene_cells(records: Sequence[RunRecord], row: str) -> dict[tuple[str, str], Figures]:
    """{(dataset, scene): the mean over the runs of that scene in Table 2 row `row`}."""
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in records:
        if r.row == row and r.scene is not None:
            groups.setdefault((r.dataset, r.scene), []).append(r)
    cells = {}
    for (dataset, scene), group in groups.items():
        cell = cell_figures(group, f"{ABLATION_ROWS[row]} on {dataset} scene {scene}")
        if cell is not None:
            cells[(dataset, scene)] = cell
    return cells
