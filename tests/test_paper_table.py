"""jaxnerf/sweep/paper_table.py: the paper's figures, which run fills which cell, the tables.

Run folders are written by hand (a config.json and a metrics.json each): nothing trains.
"""

import csv
import dataclasses
import json
import pathlib
import statistics
import subprocess
import sys

import pytest

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.reports import paper_ablation, paper_runs
from jaxnerf.reports import paper_figures as figures
from jaxnerf.sweep import paper_table as pt
from jaxnerf.sweep.plan import prepare

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_each_supplement_table_averages_to_the_papers_means():
    # The per-scene tables (3-6) and the means (Tables 1, 2) were transcribed apart: each
    # mean must be the mean of its scenes, to the paper's rounding (0.005 each side).
    tolerance = {"psnr": 0.0101, "ssim": 0.00101, "lpips": 0.00101}
    pairs = [(figures.PAPER["scenes"][d], figures.PAPER["table1"][d]) for d in figures.DATASETS]
    pairs += [
        (figures.PAPER["table6"][row], figures.PAPER["table2"][row])
        for row in figures.ABLATION_ROWS
    ]
    for scenes, mean in pairs:
        for i, metric in enumerate(tolerance):
            average = statistics.fmean(figures[i] for figures in scenes.values())
            assert abs(average - mean[i]) <= tolerance[metric], (scenes, metric)
    # Figures quoted elsewhere (the README, the task).
    assert figures.PAPER["table1"]["deepvoxels"] == (40.15, 0.991, 0.023)
    assert figures.PAPER["table1"]["blender"] == (31.01, 0.947, 0.081)
    assert figures.PAPER["table1"]["llff"] == (26.50, 0.811, 0.250)
    assert figures.PAPER["scenes"]["blender"]["lego"].psnr == 32.54
    assert figures.PAPER["scenes"]["llff"]["fern"][:2] == (25.17, 0.792)
    assert [len(figures.SCENES[d]) for d in figures.DATASETS] == [4, 8, 8]


def _preset_rows(name: str, tmp_path: pathlib.Path) -> dict[str, str | None]:
    """variant label -> the Table 2 row of that run of a sweep preset."""
    values: dict[str, list[str]] = {}
    for line in (REPO_ROOT / "experiments" / "sweeps" / name).read_text().splitlines():
        if line.startswith("--"):
            key, _, value = line[2:].partition("=")
            values.setdefault(key, []).append(value)
    lego = tmp_path / name / "lego"
    lego.mkdir(parents=True)
    for split in ("train", "test"):
        (lego / f"transforms_{split}.json").write_text("{}")
    plan = prepare(
        tmp_path / name / "s",
        base=str(REPO_ROOT / values["base"][0]),
        variants=values["variant"],
        sets=values.get("set", []),
        data_dir=str(lego),
    )
    return {
        run.setting[0]: paper_runs.ablation_row(dataclasses.asdict(run.config)) for run in plan.runs
    }


def test_the_table2_presets_fill_their_rows(tmp_path):
    # Two presets written apart from the mapping (one before it) land on the paper's rows.
    assert _preset_rows("lego_table2.flags", tmp_path) == {
        "complete": "complete",
        "no_pe_vd_h": "no_pe_vd_h",
        "no_pe": "no_pe",
        "no_vd": "no_vd",
        "no_h": "no_h",
        "L5": "L5",
        "L15": "L15",
    }
    rows = _preset_rows("paper_table2_cpu.flags", tmp_path)
    assert rows == _preset_rows("paper_table2.flags", tmp_path)
    assert sorted(rows.values()) == sorted(figures.ABLATION_ROWS)
    # Not paper settings: another L, an occupancy run, 30 images.
    assert paper_runs.ablation_row({"num_freqs_xyz": 8}) is None
    assert paper_runs.ablation_row({"sampler": "occupancy"}) is None
    assert paper_runs.ablation_row({"num_train_images": 30}) is None
    assert paper_runs.ablation_row({}) == "complete"


def _fake_run(
    root: pathlib.Path,
    name: str,
    scene: str,
    evals: dict[int, dict] | None = None,
    **fields,
) -> pathlib.Path:
    """A run folder: config.json and, per step, eval_test_<step>/metrics.json."""
    run = root / name
    run.mkdir(parents=True)
    Config(data_dir=f"/data/{scene}", train_dir=str(run), **fields).save(run / "config.json")
    for step, metrics in (evals or {}).items():
        (run / f"eval_test_{step}").mkdir()
        (run / f"eval_test_{step}" / "metrics.json").write_text(json.dumps(metrics))
    return run


def _read_csv(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def fake_sweep(tmp_path) -> pathlib.Path:
    root = tmp_path / "sweep"
    old = {"psnr": 1.0, "ssim": 0.1, "step": 5}
    _fake_run(root, "a", "lego", {5: old, 10: {"psnr": 30.0, "ssim": 0.95, "num_images": 8}})
    _fake_run(root, "b", "lego", {10: {"psnr": 31.0, "ssim": 0.96, "num_images": 8}}, seed=1)
    _fake_run(root, "c", "lego", {10: {"psnr": 28.0, "ssim": 0.93}}, use_viewdirs=False)
    fern = {10: {"psnr": 24.0, "ssim": 0.75, "lpips": 0.3}}
    _fake_run(root, "d", "fern", fern, dataset="llff", near=0.0, far=1.0)
    _fake_run(root, "e", "ship")  # Not evaluated.
    _fake_run(root, "f", "lego", {10: {"psnr": 25.0, "ssim": 0.9}}, sampler="occupancy")
    (root / "jax_cache").mkdir()  # Not a run.
    return root


def test_tables_put_each_run_in_its_cell_beside_the_papers_figure(fake_sweep, tmp_path):
    records = paper_runs.find_runs([str(fake_sweep)], [])
    assert [r.path.name for r in records] == ["a", "b", "c", "d", "e", "f"]
    written = pt.write_report(records, tmp_path / "out")
    assert sorted(p.name for p in written) == [
        "ablation_differences.csv",
        "paper_tables.md",
        "table1.csv",
        "table2.csv",
        "tables_per_scene.csv",
    ]
    table1 = {row["--dataset"]: row for row in _read_csv(tmp_path / "out" / "table1.csv")}
    lego_mean = (30.0 + 31.0) / 2  # The newest evaluation of each seed, not step 5's.
    assert float(table1["blender"]["PSNR↑ ours"]) == lego_mean
    assert table1["blender"]["scenes"] == "1 of 8"
    assert table1["blender"]["PSNR↑ paper"] == "31.01"
    assert table1["blender"]["PSNR↑ ours − paper"] == ""  # 1 scene against 8: no difference.
    assert table1["blender"]["LPIPS↓ ours"] == "not computed"
    assert table1["deepvoxels"]["PSNR↑ ours"] == "" and table1["deepvoxels"]["scenes"] == "0 of 4"
    scenes = {row["folder"]: row for row in _read_csv(tmp_path / "out" / "tables_per_scene.csv")}
    assert len(scenes) == 16  # Blender's and LLFF's scenes; no DeepVoxels run, no table.
    lego = scenes["lego"]
    assert float(lego["PSNR↑ ours − paper"]) == pytest.approx(lego_mean - 32.54)
    assert lego["runs"] == "2" and scenes["ship"]["PSNR↑ ours"] == ""
    assert float(scenes["fern"]["LPIPS↓ ours − paper"]) == pytest.approx(0.3 - 0.280)
    table2 = {
        (row["table"][:15], row["row"]): row for row in _read_csv(tmp_path / "out" / "table2.csv")
    }
    no_vd = table2[("Table 2 on Lego", "no_vd")]
    assert (no_vd["PSNR↑ paper"], no_vd["PSNR↑ ours"]) == ("29.93", "28.0")  # Table 6, lego.
    assert table2[("Table 2 on Lego", "no_h")]["PSNR↑ ours"] == ""
    assert table2[("Table 2: mean o", "no_vd")]["PSNR↑ paper"] == "27.66"
    report = (tmp_path / "out" / "paper_tables.md").read_text()
    assert "arXiv:2003.08934" in report
    assert "| 9) Complete Model | complete | 2 | 32.54 | 30.50 | -2.04 |" in report
    assert f"`{fake_sweep / 'e'}`: not evaluated" in report
    assert f"`{fake_sweep / 'f'}`: its setting is none of the paper's" in report


def test_a_cell_holds_one_setting(fake_sweep):
    _fake_run(fake_sweep, "g", "lego", {10: {"psnr": 20.0, "ssim": 0.8}}, net_width=64)
    with pytest.raises(ConfigError, match="both fill 9\\) Complete Model on blender scene lego"):
        pt.table1(paper_runs.find_runs([str(fake_sweep)], []))
    with pytest.raises(ConfigError, match="no run folders"):
        paper_runs.find_runs([str(fake_sweep / "jax_cache")], [])
    with pytest.raises(ConfigError, match="holds no config.json"):
        paper_runs.find_runs([], [str(fake_sweep / "jax_cache")])


def test_cli_writes_the_tables(fake_sweep, tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxnerf.sweep.paper_table",
            f"--runs={fake_sweep / 'a'},{fake_sweep / 'd'}",
            f"--out={tmp_path / 'out'}",
        ],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "Read 2 runs (2 evaluated)" in result.stdout
    assert (tmp_path / "out" / "paper_tables.md").is_file()
    assert not (tmp_path / "out" / "table2.csv").exists()  # No ablation run.


def test_labelled_occupancy_runs_give_table2_as_differences_with_seed_noise(tmp_path):
    # A sweep of the built-in scene (no paper scene) with the occupancy sampler: rows
    # come from the sweep's variant labels, statistics over seeds.
    root = tmp_path / "sweep"
    occupancy = dict(sampler="occupancy")
    complete = [28.9, 29.1, 29.0]
    for seed, psnr in enumerate(complete):
        _fake_run(root, f"variant=complete,seed={seed}__0000000{seed}", "builtin",
                  {10: {"psnr": psnr, "ssim": 0.96, "lpips": 0.01 + 0.001 * seed,
                        "lpips_weights": {"backbone": "alex"}}},
                  seed=seed, **occupancy)  # fmt: skip
    no_pe = [26.0, 26.4, 26.2]
    for seed, psnr in enumerate(no_pe):
        _fake_run(root, f"variant=no_pe,seed={seed}__1000000{seed}", "builtin",
                  {10: {"psnr": psnr, "ssim": 0.93, "lpips": 0.05}},
                  seed=seed, num_freqs_xyz=0, num_freqs_dir=0, **occupancy)  # fmt: skip
    # One seed, 0.05 dB above the complete model: within its noise.
    _fake_run(root, "variant=L15,seed=0__20000000", "builtin",
              {10: {"psnr": 29.05, "ssim": 0.96, "lpips": 0.011}},
              num_freqs_xyz=15, num_freqs_dir=6, **occupancy)  # fmt: skip
    # An L-sweep point (not a Table 2 label) is in no row.
    _fake_run(root, "variant=L2,seed=0__30000000", "builtin",
              {10: {"psnr": 27.0, "ssim": 0.95}}, num_freqs_xyz=2, **occupancy)  # fmt: skip
    records = paper_runs.find_runs([str(root)], [])
    [table] = paper_ablation.ablation_tables(records)
    # The no_pe runs record no weights: the table says so rather than guess.
    assert (table.scene, table.sampler) == ("builtin", "occupancy")
    assert table.lpips_backbones == ("alex", "unrecorded")
    rows = {r.row: r for r in table.rows}
    assert list(rows) == ["no_pe", "L15", "complete"]  # The paper's order.
    d = rows["no_pe"].differences[0]
    s_c, s_p = statistics.stdev(complete), statistics.stdev(no_pe)
    assert d.value == pytest.approx(statistics.fmean(no_pe) - statistics.fmean(complete))
    assert d.sigma == pytest.approx((s_c**2 / 3 + s_p**2 / 3) ** 0.5) and not d.borrowed
    assert d.resolved and d.verdict(rows["no_pe"].paper[0]) == "lower: same sign as the paper"
    assert rows["no_pe"].paper[0] == pytest.approx(28.77 - 31.01)  # Table 2's mean.
    one = rows["L15"].differences[0]
    assert one.borrowed == "reference"
    assert one.sigma == pytest.approx((s_c**2 / 1 + s_c**2 / 3) ** 0.5)
    assert not one.resolved and one.verdict(0.2).startswith("within seed noise")
    assert rows["complete"].differences == (None, None, None)
    lpips = rows["complete"].spreads[2]
    assert lpips.mean == pytest.approx(0.011) and lpips.std == pytest.approx(0.001)
    written = pt.write_report(records, tmp_path / "out")
    assert tmp_path / "out" / "ablation_differences.csv" in written
    md = (tmp_path / "out" / "paper_tables.md").read_text()
    assert "## Table 2 on builtin (occupancy sampler)" in md and "Marked *: one seed" in md
    assert "| 2) No Pos. Encoding | 0,1,2 | 26.20 ± 0.20 |" in md
    csv_rows = {r["row"]: r for r in _read_csv(tmp_path / "out" / "ablation_differences.csv")}
    assert float(csv_rows["no_pe"]["psnr_diff"]) == pytest.approx(d.value)
    assert csv_rows["L15"]["psnr_std"] == "" and csv_rows["L15"]["seeds"] == "0"


def test_one_seed_on_both_sides_claims_no_ordering():
    from jaxnerf.reports import seed_noise

    d = seed_noise.difference(seed_noise.spread([30.0]), seed_noise.spread([31.0]))
    assert d.sigma is None and not d.resolved and "no ordering" in d.verdict(-1.0)
    far = seed_noise.difference(seed_noise.spread([35.0, 35.2]), seed_noise.spread([30.0]))
    assert far.borrowed == "setting" and far.verdict(-1.0) == "higher: opposite to the paper"


def test_the_findings_presets_define_table2_alike_on_both_scenes():
    def variants(name):
        lines = (REPO_ROOT / "experiments" / "sweeps" / name).read_text().splitlines()
        pairs = [line.removeprefix("--variant=").split(":", 1) for line in lines
                 if line.startswith("--variant=")]  # fmt: skip
        return dict(pairs)

    demo, lego = variants("findings_demo.flags"), variants("findings_lego.flags")
    assert set(figures.ABLATION_ROWS) <= set(demo) and set(figures.ABLATION_ROWS) <= set(lego)
    assert {row: demo[row] for row in figures.ABLATION_ROWS} == {
        row: lego[row] for row in figures.ABLATION_ROWS
    }
    assert demo["complete"] == ""
    # "No hierarchical" on this sampler: the grid never updated, every ray thinned to
    # the samples_per_ray budget of both presets (7), in training and in rendering.
    assert "grid_warmup_steps=1000000" in demo["no_h"]
    assert "max_samples_per_ray=7,render_max_samples_per_ray=7" in demo["no_h"]


def test_an_encoding_sweep_keeps_hash_runs_out_of_the_papers_cells(tmp_path):
    # --grid=encoding=positional,hash on the paper's setting: the hash run fills no cell
    # of the paper's tables (it is not the paper's model) and says what it is; labelled
    # by variants, each encoding gets its own Table 2 of differences.
    assert paper_runs.ablation_row({"encoding": "hash"}) is None
    assert paper_runs.ablation_row({"viewdir_encoding": "spherical_harmonics"}) is None
    root = tmp_path / "sweep"
    _fake_run(root, "encoding=positional,seed=0__00000000", "lego",
              {10: {"psnr": 30.0, "ssim": 0.95}})  # fmt: skip
    _fake_run(root, "encoding=hash,seed=0__00000001", "lego",
              {10: {"psnr": 33.0, "ssim": 0.97}}, encoding="hash")  # fmt: skip
    for encoding, psnr in [("positional", 25.0), ("hash", 27.0)]:
        for variant, drop in [("complete", 0.0), ("no_vd", 1.0)]:
            _fake_run(root, f"variant={variant},encoding={encoding},seed=0__1{psnr:.0f}{variant}",
                      "builtin", {10: {"psnr": psnr - drop, "ssim": 0.9}},
                      sampler="occupancy", encoding=encoding,
                      use_viewdirs=variant == "complete")  # fmt: skip
    records = paper_runs.find_runs([str(root)], [])
    tables = paper_ablation.ablation_tables(records)
    assert sorted((t.encoding, t.setting) for t in tables) == [
        ("hash", "occupancy sampler, hash encoding"),
        ("positional", "occupancy sampler"),
    ]
    for t in tables:
        [no_vd] = [r for r in t.rows if r.row == "no_vd"]
        assert no_vd.differences[0].value == pytest.approx(-1.0)
    pt.write_report(records, tmp_path / "out")
    table1 = {row["--dataset"]: row for row in _read_csv(tmp_path / "out" / "table1.csv")}
    assert float(table1["blender"]["PSNR↑ ours"]) == 30.0  # The positional run alone.
    md = (tmp_path / "out" / "paper_tables.md").read_text()
    assert "## Table 2 on builtin (occupancy sampler, hash encoding)" in md
    assert "hash 16x2, 2^19 rows, 16-1024 cells" in md
    assert f"`{root / 'encoding=hash,seed=0__00000001'}`: its setting is none" in md
    csv_rows = _read_csv(tmp_path / "out" / "ablation_differences.csv")
    assert sorted({r["encoding"] for r in csv_rows}) == ["hash", "positional"]


def test_folder_list_joins_the_comma_pieces_of_a_sweep_run_folder(tmp_path):
    from jaxnerf.reports import run_folders

    sweep_run = tmp_path / "variant=no_h,seed=0__1a2b3c4d"
    plain = tmp_path / "lego_cpu"
    sweep_run.mkdir()
    plain.mkdir()
    # What absl's list flag makes of --runs=PLAIN,SWEEP_RUN,MISSING: split at every comma.
    pieces = f"{plain},{sweep_run},{tmp_path / 'missing'}".split(",")
    assert len(pieces) == 4
    expected = [str(plain), str(sweep_run), str(tmp_path / "missing")]
    assert run_folders.folder_list(pieces) == expected
    # A piece that names a folder of its own stays one run.
    (tmp_path / "variant=no_h").mkdir()
    assert run_folders.folder_list(str(sweep_run).split(",")) == [
        str(tmp_path / "variant=no_h"),
        "seed=0__1a2b3c4d",
    ]
