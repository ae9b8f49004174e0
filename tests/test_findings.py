"""jaxnerf/sweep/findings.py: the L and sample-budget axes read off a sweep's runs, the
time-to-quality curves, the report. Run folders are written by hand: nothing trains."""

import json
import pathlib
import statistics
import subprocess
import sys

import pytest

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.sweep import findings

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
OCCUPANCY = dict(sampler="occupancy", march_steps=384, samples_per_ray=7, max_samples_per_ray=24)


def _run(root, name, psnr, seed=0, log=(), measured=None, **fields):
    run = root / name
    run.mkdir(parents=True)
    values = {**OCCUPANCY, **fields}
    Config(data_dir="/data/builtin", train_dir=str(run), seed=seed, **values).save(
        run / "config.json"
    )
    (run / "eval_test_10").mkdir()
    metrics = {"psnr": psnr, "ssim": 0.9, "lpips": 0.05}
    if measured is not None:  # The evaluation's network evaluations per ray.
        metrics["samples_per_ray"] = measured
    (run / "eval_test_10" / "metrics.json").write_text(json.dumps(metrics))
    (run / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in log))
    return run


def _timed_log(start_psnr, seconds_per_step):
    rows = []
    for step in (100, 200, 300):
        rows.append({"step": step, "loss": 0.1, "attempt_seconds": step * seconds_per_step})
        rows.append({"step": step, "val_psnr": start_psnr + step / 100})
    return rows


@pytest.fixture
def sweep_dir(tmp_path):
    root = tmp_path / "sweep"
    for seed, psnr in enumerate([29.0, 29.2, 29.4]):
        _run(root, f"variant=complete,seed={seed}__a{seed}", psnr, seed,
             _timed_log(20.0 + seed, 0.5), measured=5.0 + seed)  # fmt: skip
    for seed, psnr in enumerate([25.0, 25.4]):
        _run(root, f"variant=L0,seed={seed}__b{seed}", psnr, seed, num_freqs_xyz=0)
    _run(root, "variant=L4,seed=0__c0", 28.0, num_freqs_xyz=4)
    # Table 2's L=15 also changes the directions' L: not a point of the L axis.
    _run(root, "variant=L15,seed=0__d0", 29.3, num_freqs_xyz=15, num_freqs_dir=6)
    s2 = dict(march_steps=768, samples_per_ray=14, max_samples_per_ray=48)
    _run(root, "variant=S2,seed=0__e0", 29.8, **s2)
    for seed in (0, 1):  # no_pe: slower to rise; seed 1 was resumed (its clock restarts).
        log = _timed_log(15.0, 0.4)
        if seed == 1:
            log[2]["attempt_seconds"] = 1.0
        _run(root, f"variant=no_pe,seed={seed}__f{seed}", 26.0, seed, log,
             num_freqs_xyz=0, num_freqs_dir=0)  # fmt: skip
    return root


def test_axes_hold_the_settings_that_change_one_thing_of_the_complete_model(sweep_dir):
    axes = findings.axes(findings.read_runs([str(sweep_dir)]))
    assert [(p.x, len(p.runs)) for p in axes["L"]] == [(0, 2), (4, 1), (10, 3)]
    l0, _, complete = axes["L"]
    assert complete.difference is None
    assert complete.psnr.mean == pytest.approx(29.2) and complete.psnr.std == pytest.approx(0.2)
    d = l0.difference
    assert d.value == pytest.approx(25.2 - 29.2)
    assert d.sigma == pytest.approx((0.2**2 / 3 + statistics.stdev([25.0, 25.4]) ** 2 / 2) ** 0.5)
    assert d.verdict() == "lower"
    # The sample axis: placed by the evaluations per ray the evaluation measured (the
    # complete model's mean over its seeds) or, without that, the budget.
    assert [(p.x, p.name) for p in axes["samples"]] == [
        (6.0, "384 steps, budget 7/ray"),
        (14, "768 steps, budget 14/ray"),
    ]


def test_time_to_quality_averages_the_seeds_that_trained_in_one_attempt(sweep_dir):
    curves = findings.time_to_quality(findings.read_runs([str(sweep_dir)]))
    complete = curves["complete"]
    assert [p[0] for p in complete] == [50.0, 100.0, 150.0]
    assert complete[0][1] == pytest.approx(22.0) and complete[0][3] == 3  # (21+22+23)/3
    assert curves["no_pe"][0][3] == 1  # The resumed seed is left out.


@pytest.mark.slow
def test_report_and_cli(sweep_dir, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "jaxnerf.sweep.findings", f"--sweep_dir={sweep_dir}",
         f"--out={tmp_path / 'out'}", "--title=fake"],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    md = (tmp_path / "out" / "findings.md").read_text()
    assert "| 0 | L=0 | 0,1 | 25.20 ± 0.28 |" in md
    assert "| 10 | L=10 (complete model) | 0,1,2 | 29.20 ± 0.20 |" in md
    for name in ("psnr_vs_L.png", "psnr_vs_samples.png", "time_to_quality.png"):
        assert (tmp_path / "out" / name).stat().st_size > 1000
    rows = (tmp_path / "out" / "findings.csv").read_text().splitlines()
    assert rows[0].startswith("axis,x,setting,seeds,psnr_mean") and len(rows) == 1 + 3 + 2


def test_without_a_complete_model_it_says_what_it_needs(tmp_path):
    _run(tmp_path / "s", "variant=L0,seed=0__b0", 25.0, num_freqs_xyz=0)
    with pytest.raises(ConfigError, match="labelled complete"):
        findings.axes(findings.read_runs([str(tmp_path / "s")]))
    with pytest.raises(ConfigError, match="no such folder"):
        findings.read_runs([str(tmp_path / "nowhere")])
