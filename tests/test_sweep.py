"""jaxnerf/sweep/: parsing the grid, naming runs, results, and a tiny sweep end to end.

The end-to-end tests start real train and eval processes, whose JAX start and compiles
take seconds each, so they share one module-scoped sweep of two runs and work on copies.
"""

import csv
import dataclasses
import fcntl
import json
import math
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time
import types

import pytest

from jaxnerf import config as config_lib
from jaxnerf import config_flags
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.scenes import builtin as scene
from jaxnerf.sweep.axes import parse_grid, parse_seeds, parse_sets, parse_variants
from jaxnerf.sweep.base import read_base
from jaxnerf.sweep.plan import NOT_HASHED, Plan, Run, prepare
from jaxnerf.sweep.ray_backend import RayBackend, parse_resources
from jaxnerf.sweep.ray_connect import import_ray
from jaxnerf.sweep.report import TIMING_COLUMNS, write_results
from jaxnerf.sweep.results import collect_results
from jaxnerf.sweep.runner import LocalBackend, Sweeper
from jaxnerf.sweep.state import STATUS_FILE, is_finished

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# The network of conftest's tiny_config without fine samples, which compiles fastest;
# 16 px images are the smallest SSIM accepts.
TINY_BASE = """\
--num_fine_samples=0
--net_depth=2
--net_width=16
--skip_layer=0
--net_width_viewdirs=8
--num_coarse_samples=8
--batch_size=64
--max_steps=10
--checkpoint_every=5
--print_every=5
--chunk=256
--lr_init=5e-3
--lr_final=5e-4
"""
TINY_GRID = ["num_freqs_xyz=0,2"]


def _fake_scene(path: pathlib.Path, dataset: str = "blender") -> pathlib.Path:
    """A folder holding only the files a sweep looks for: enough to plan it, not to train."""
    path.mkdir(parents=True)
    if dataset == "llff":
        (path / "poses_bounds.npy").write_bytes(b"")
    elif dataset == "deepvoxels":
        # The near/far are the scene's: one camera 4 from the origin gives 3 and 5.
        for sub in ("pose", "rgb"):
            (path / "train" / sub).mkdir(parents=True)
        (path / "train" / "intrinsics.txt").write_text("100 32 32\n0 0 0\n0\n1\n64 64\n")
        (path / "train" / "pose" / "0.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 4 0 0 0 1")
        (path / "train" / "rgb" / "0.png").write_bytes(b"")
    else:
        for split in ("train", "test"):
            (path / f"transforms_{split}.json").write_text(json.dumps({"frames": []}))
    return path


@pytest.fixture
def fake_scene(tmp_path) -> pathlib.Path:
    return _fake_scene(tmp_path / "lego")


def _sweep_cli(*args: str, cache_dir: pathlib.Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    if cache_dir:
        # One compilation cache for the sweeps of a test and their copies (the default,
        # <sweep_dir>/jax_cache, misses in a copy), caching every compile however quick.
        env.update(
            JAX_COMPILATION_CACHE_DIR=str(cache_dir),
            JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        )
    return subprocess.run(
        [sys.executable, "-m", "jaxnerf.sweep", *args],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        env=env,
        timeout=300,
    )


# ---------------------------------------------------------------------------------------
# Parsing.


def test_grid_values_are_parsed_by_field_type():
    axes = parse_grid(
        ["num_freqs_xyz=0,4,10", "use_viewdirs=true,0", "lr_init=1e-3,5e-4", "dataset=blender"]
    )
    assert [axis.name for axis in axes] == ["num_freqs_xyz", "use_viewdirs", "lr_init", "dataset"]
    values = [[v for p in axis.points for _, v in p.overrides] for axis in axes]
    assert values == [[0, 4, 10], [True, False], [1e-3, 5e-4], ["blender"]]
    assert [type(v[0]) for v in values] == [int, bool, float, str]
    assert [p.label for p in axes[1].points] == ["true", "false"]
    assert [p.name_part for p in axes[2].points] == ["lr_init=0.001", "lr_init=0.0005"]
    assert [axis.numeric for axis in axes] == [True, False, True, False]


@pytest.mark.parametrize(
    "spec, fragments",
    [
        ("num_freqz_xyz=0,4", ["unknown config field", "did you mean num_freqs_xyz?"]),
        ("num_freqs_xyz=0,a", ["'a' is not an integer"]),
        ("num_freqs_xyz=4.5", ["'4.5' is not an integer"]),
        ("use_viewdirs=yes", ["'yes' is not a bool", "true, false, 1 or 0"]),
        ("lr_init=fast", ["'fast' is not a number"]),
        ("lr_init=inf", ["lr_init must be finite"]),
        ("num_freqs_xyz", ["expected name=value1,value2"]),
        ("num_freqs_xyz=0,,4", ["empty value"]),
        ("num_freqs_xyz=4,4", ["listed twice"]),
        ("seed=0,1", ["seed is set by the sweep", "--seeds"]),
        ("train_dir=a,b", ["--sweep_dir"]),
        ("eval_max_images=1,2", ["--eval_max_images"]),
    ],
)
def test_bad_grid_flags_raise_errors_naming_the_flag(spec, fragments):
    with pytest.raises(ConfigError) as info:
        parse_grid([spec])
    assert str(info.value).startswith(f"--grid={spec}: ")
    for fragment in fragments:
        assert fragment in str(info.value)


def test_a_field_is_swept_by_one_grid_flag():
    with pytest.raises(ConfigError, match="swept by an earlier --grid"):
        parse_grid(["num_freqs_xyz=0", "num_freqs_xyz=4"])


def test_sets_and_seeds_parse_and_name_the_flag_on_errors():
    assert parse_sets(["max_steps=300", "white_background=0"]) == {
        "max_steps": 300,
        "white_background": False,
    }
    assert parse_seeds("0,1, 2") == [0, 1, 2]
    assert parse_seeds("") is None
    for spec in ["max_steps", "max_steps=3.5", "seed=1", "nosuch=1"]:
        with pytest.raises(ConfigError, match=re.escape(f"--set={spec}: ")):
            parse_sets([spec])
    with pytest.raises(ConfigError, match="earlier --set"):
        parse_sets(["max_steps=1", "max_steps=2"])
    for text in ["0,a", "1,1", "-1"]:
        with pytest.raises(ConfigError, match=re.escape(f"--seeds={text}: ")):
            parse_seeds(text)


def test_variants_are_one_axis_of_named_overrides():
    axis = parse_variants(
        ["complete:", "no_h:num_fine_samples=0,num_coarse_samples=128", "use_viewdirs=false"], []
    )
    assert axis.name == "variant" and not axis.numeric
    assert [p.label for p in axis.points] == ["complete", "no_h", "use_viewdirs=false"]
    assert [p.name_part for p in axis.points] == [
        "variant=complete",
        "variant=no_h",
        "use_viewdirs=false",
    ]
    assert axis.points[0].overrides == ()
    assert axis.points[1].overrides == (("num_fine_samples", 0), ("num_coarse_samples", 128))
    grid = parse_grid(["num_fine_samples=0,64"])
    bad = [
        (["num_fine_samples=0"], grid, "also swept by --grid"),
        (["a:", "a:max_steps=1"], [], "used twice"),
        (["a:", "b:"], [], "same overrides"),
        (["a b:max_steps=1"], [], "a label holds"),
        (["x:max_steps=1,max_steps=2"], [], "set twice"),
        (["x:use_viewdirs=maybe"], [], "--variant=x:use_viewdirs=maybe: 'maybe' is not a bool"),
    ]
    for specs, axes, fragment in bad:
        with pytest.raises(ConfigError, match=re.escape(fragment)):
            parse_variants(specs, axes)


# ---------------------------------------------------------------------------------------
# Planning: validation and names.


def test_every_config_is_validated_before_anything_is_written(tmp_path, fake_scene):
    with pytest.raises(ConfigError) as info:
        prepare(tmp_path / "s", grid=["num_coarse_samples=32,2"], data_dir=str(fake_scene))
    message = str(info.value)
    assert message.startswith("Run num_coarse_samples=2,seed=0: ")
    assert "--num_fine_samples > 0 needs --num_coarse_samples >= 3" in message
    assert not (tmp_path / "s").exists()
    with pytest.raises(ConfigError, match="--set=num_freqs_xyz=...: num_freqs_xyz is also swept"):
        prepare(
            tmp_path / "s",
            grid=["num_freqs_xyz=0,4"],
            sets=["num_freqs_xyz=10"],
            data_dir=str(fake_scene),
        )
    with pytest.raises(ConfigError, match="--base=nowhere.flags: no such flagfile"):
        prepare(tmp_path / "s", base="nowhere.flags", data_dir=str(fake_scene))
    with pytest.raises(ConfigError, match="no transforms_train.json there, which a 'blender'"):
        prepare(tmp_path / "s", data_dir=str(tmp_path))
    with pytest.raises(ConfigError, match="nowhere: no such folder"):
        prepare(tmp_path / "s", data_dir=str(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match="--sweep_dir is required"):
        prepare("", data_dir=str(fake_scene))


@pytest.mark.slow
def test_run_names_are_readable_stable_and_distinct(tmp_path):
    lego = _fake_scene(tmp_path / "here" / "lego")
    grid = ["num_freqs_xyz=0,4", "use_viewdirs=true,false"]

    def plan(sets=("max_steps=300",), data_dir=lego, sweep_dir=tmp_path / "s"):
        return prepare(sweep_dir, grid=grid, sets=sets, seeds="0,1", data_dir=str(data_dir))

    runs = plan().runs
    names = [run.name for run in runs]
    assert len(set(names)) == len(names) == 8
    assert re.fullmatch(r"num_freqs_xyz=0,use_viewdirs=true,seed=0__[0-9a-f]{8}", names[0])
    assert re.fullmatch(r"num_freqs_xyz=4,use_viewdirs=false,seed=1__[0-9a-f]{8}", names[-1])
    assert all(run.run_dir == tmp_path / "s" / run.name for run in runs)
    # The same sweep on another machine: the data and the sweep folder elsewhere.
    elsewhere = _fake_scene(tmp_path / "there" / "lego")
    assert [r.name for r in plan(data_dir=elsewhere, sweep_dir=tmp_path / "t").runs] == names
    # Logging and checkpoint intervals, and fields set to their defaults, do not change
    # what a run is ...
    logged = plan(sets=("max_steps=300", "print_every=7", "checkpoint_every=9", "chunk=512"))
    assert [r.name for r in logged.runs] == names
    assert [r.name for r in plan(sets=("max_steps=300", "lindisp=false")).runs] == names
    # ... what is trained does, and so does the scene, though the swept values are equal.
    for other in (plan(sets=("max_steps=301",)), plan(data_dir=_fake_scene(tmp_path / "ship"))):
        assert [r.description for r in other.runs] == [r.description for r in runs]
        assert not {r.name for r in other.runs} & set(names)
    # The hash does not depend on Python's per-process hash seed.
    code = (
        "import json, sys; from jaxnerf.sweep.plan import prepare; "
        "p = prepare(sys.argv[1], grid=json.loads(sys.argv[2]), sets=['max_steps=300'], "
        "seeds='0,1', data_dir=sys.argv[3]); print(json.dumps([r.name for r in p.runs]))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "s"), json.dumps(grid), str(lego)],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        env=dict(os.environ, PYTHONHASHSEED="12345"),
        check=True,
    )
    assert json.loads(result.stdout) == names


def test_a_run_trained_with_other_values_is_reported_not_reused(tmp_path, fake_scene, capsys):
    plan = prepare(tmp_path / "s", data_dir=str(fake_scene), eval_max_images=1)
    (run,) = plan.runs
    _fake_metrics(run, psnr=30.0, eval_max_images=1)
    # As if trained when density_noise defaulted to 0.5: the same name, another config.
    dataclasses.replace(run.config, density_noise=0.5).save(run.run_dir / "config.json")
    assert Sweeper(plan).run_one(1, run) == "failed"
    assert (
        "trained with other values: density_noise (saved 0.5, now 0.0)" in capsys.readouterr().out
    )
    assert not collect_results(plan)[0].finished
    run.config.save(run.run_dir / "config.json")
    assert Sweeper(plan).run_one(1, run) == "skipped"
    assert collect_results(plan)[0].psnr == 30.0


def test_unhashed_fields_are_ones_train_lets_change_on_resume():
    assert NOT_HASHED <= config_lib.SAFE_TO_CHANGE_ON_RESUME


def test_without_base_or_data_dir_the_demo_preset_applies(tmp_path, monkeypatch):
    # As for jaxnerf.train. A stand-in for the built-in scene saves generating it.
    monkeypatch.setattr(
        scene, "builtin_scene_dir", lambda: _fake_scene(tmp_path / "builtin_v1_seed0_size64")
    )
    (run,) = prepare(tmp_path / "s").runs
    for name, value in config_flags.demo_preset().items():
        if name != "eval_at_end":
            assert getattr(run.config, name) == value, name
    # The sweep sets the evaluation: its --eval_max_images, at the end of training.
    assert run.config.eval_at_end is True


def _read_sweep_flagfile(path: pathlib.Path) -> dict[str, list[str]]:
    values: dict[str, list[str]] = {}
    for raw_line in path.read_text().splitlines():
        line = raw_line.strip()
        if line and not line.startswith("#"):
            name, _, value = line.removeprefix("--").partition("=")
            values.setdefault(name, []).append(value)
    return values


@pytest.mark.parametrize(
    "preset",
    sorted((REPO_ROOT / "experiments" / "sweeps").glob("*.flags")),
    ids=lambda path: path.name,
)
def test_presets_are_valid_sweeps(preset, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)  # Presets name their files from the repository root.
    values = _read_sweep_flagfile(preset)
    known = {"sweep_dir", "base", "data_dir", "scenes", "grid", "variant", "set", "seeds"}
    assert set(values) <= known | {"eval_max_images", "parallel"}
    base = values.get("base", [""])[0]
    dataset = read_base(base).get("dataset", "blender")
    # Stand-ins of the preset's scenes, under the same folder names.
    scene_names = [pathlib.Path(p).name for p in values.get("scenes", [""])[0].split(",") if p]
    scenes = [_fake_scene(tmp_path / "data" / name, dataset) for name in scene_names]
    plan = prepare(
        tmp_path / "s",
        base=base,
        grid=values.get("grid", []),
        variants=values.get("variant", []),
        sets=values.get("set", []),
        seeds=values.get("seeds", [""])[0],
        data_dir="" if scenes else str(_fake_scene(tmp_path / "scene", dataset)),
        scenes=",".join(str(path) for path in scenes),
        eval_max_images=int(values.get("eval_max_images", ["0"])[0]),
    )
    assert plan.runs and plan.scenes == tuple(scenes) and not plan.skipped_scenes
    if dataset == "deepvoxels":  # The preset's bounds, else those taken from the cameras.
        given = dict(item.split("=", 1) for item in values.get("set", []))
        bounds = (float(given.get("near", 3.0)), float(given.get("far", 5.0)))
        assert {(run.config.near, run.config.far) for run in plan.runs} == {bounds}
    assert values["sweep_dir"][0].startswith("runs/")  # Ignored by git.


@pytest.mark.slow
def test_cli_reports_a_bad_flag_in_one_line(tmp_path):
    result = _sweep_cli("--grid=num_freqz_xyz=0,4", f"--sweep_dir={tmp_path / 's'}")
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("jaxnerf: error: --grid=num_freqz_xyz=0,4: unknown config field")
    # The local backend's flags given to the Ray backend: one line naming Ray's own.
    result = _sweep_cli("--backend=ray", "--parallel=2", f"--sweep_dir={tmp_path / 's'}")
    (line,) = result.stderr.strip().splitlines()
    assert result.returncode == 2 and "--ray_cpus_per_run" in line, result.stderr


@pytest.mark.slow
def test_cli_dry_run_lists_a_preset(tmp_path, fake_scene):
    result = _sweep_cli(
        "--flagfile=experiments/sweeps/smoke.flags",
        f"--data_dir={fake_scene}",
        f"--sweep_dir={tmp_path / 's'}",
        "--dry_run",
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.count("[to run]") == 8
    assert "num_freqs_xyz=4,num_fine_samples=16,seed=1__" in result.stdout
    assert not (tmp_path / "s").exists()


# ---------------------------------------------------------------------------------------
# Several scenes.


def test_scenes_are_the_first_axis_and_folders_without_a_scene_are_skipped(tmp_path):
    parent = tmp_path / "nerf_synthetic"
    lego, ship = _fake_scene(parent / "lego"), _fake_scene(parent / "ship")
    (parent / "notes").mkdir()
    (parent / ".cache").mkdir()
    missing = tmp_path / "nowhere"
    plan = prepare(
        tmp_path / "s",
        grid=["num_freqs_xyz=0,4"],
        scenes=f"{missing},{ship}",
        scenes_dir=str(parent),
        sets=["max_steps=300"],
    )
    assert plan.scenes == (ship, lego)  # --scenes first, then --scenes_dir by name, once.
    assert plan.skipped_scenes == (
        (str(missing), "no such folder"),
        (str(parent / "notes"), "no transforms_train.json there, which a 'blender' scene has"),
    )
    assert [axis.name for axis in plan.axes] == ["scene", "num_freqs_xyz"]
    assert [r.description for r in plan.runs] == [
        f"scene={scene},num_freqs_xyz={freqs},seed=0"
        for scene in ("ship", "lego")
        for freqs in (0, 4)
    ]
    assert [pathlib.Path(r.config.data_dir) for r in plan.runs] == [ship, ship, lego, lego]
    # A scene's runs are the runs a --data_dir sweep of that scene makes: the same hashes.
    alone = prepare(
        tmp_path / "s", grid=["num_freqs_xyz=0,4"], data_dir=str(lego), sets=["max_steps=300"]
    )
    assert [r.config_hash for r in alone.runs] == [r.config_hash for r in plan.runs[2:]]
    untracked = [dataclasses.replace(r.config, train_dir="") for r in alone.runs]
    assert untracked == [dataclasses.replace(r.config, train_dir="") for r in plan.runs[2:]]
    assert plan.description["scenes"] == ["ship", "lego"]
    # The scene folders are checked for the runs' dataset format.
    llff = prepare(
        tmp_path / "t",
        sets=["dataset=llff", "near=0", "far=1"],
        scenes=f"{_fake_scene(tmp_path / 'fern', 'llff')},{lego}",
    )
    assert llff.scenes == (tmp_path / "fern",)
    assert "no poses_bounds.npy there" in llff.skipped_scenes[0][1]


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"scenes": "{lego}", "data_dir": "{lego}"}, "give one or the other"),
        ({"scenes": "{lego},,{lego}"}, "empty entry"),
        ({"scenes": "{lego},{other}"}, "Two scenes are named 'lego'"),
        ({"scenes": "{tmp}"}, "no folder holds a scene"),
        ({"scenes_dir": "{tmp}/nowhere"}, "no such folder"),
        ({"scenes_dir": "{lego}/train"}, "no such folder"),
    ],
)
def test_bad_scene_flags_raise_one_error(tmp_path, kwargs, fragment):
    paths = {
        "lego": _fake_scene(tmp_path / "lego"),
        "other": _fake_scene(tmp_path / "other" / "lego"),
        "tmp": tmp_path,
    }
    kwargs = {k: v.format(**paths) for k, v in kwargs.items()}
    with pytest.raises(ConfigError, match=re.escape(fragment)):
        prepare(tmp_path / "s", **kwargs)


@pytest.mark.slow
def test_results_have_per_scene_rows_and_the_mean_over_scenes(tmp_path):
    parent = tmp_path / "scenes"
    for name in ("chair", "lego", "ship"):
        _fake_scene(parent / name)
    (parent / "junk").mkdir()
    plan = prepare(
        tmp_path / "s",
        scenes_dir=str(parent),
        variants=["a:", "b:use_viewdirs=false"],
        seeds="0,1",
        eval_max_images=1,
    )
    psnr = {}
    for i, run in enumerate(plan.runs):
        scene, variant = run.setting
        if (scene, variant) == ("ship", "b"):
            continue  # Not finished.
        psnr[run.name] = 20.0 + i
        _fake_metrics(run, psnr=psnr[run.name], eval_max_images=1)
    written, _ = write_results(plan, "python -m jaxnerf.sweep ...")
    assert "results_scene_mean.csv" in {p.name for p in written}
    runs = _read_csv(plan.sweep_dir / "results.csv")
    assert [(r["scene"], r["variant"], r["seed"]) for r in runs[:3]] == [
        ("chair", "a", "0"),
        ("chair", "a", "1"),
        ("chair", "b", "0"),
    ]
    summary = _read_csv(plan.sweep_dir / "results_summary.csv")
    assert [(s["scene"], s["variant"], s["finished"]) for s in summary] == [
        ("chair", "a", "2"),
        ("chair", "b", "2"),
        ("lego", "a", "2"),
        ("lego", "b", "2"),
        ("ship", "a", "2"),
        ("ship", "b", "0"),
    ]
    # Independently: each scene's mean over seeds, then their mean.
    per_scene: dict[tuple[str, str], list[float]] = {}
    for run in plan.runs:
        if run.name in psnr:
            per_scene.setdefault(run.setting, []).append(psnr[run.name])
    means = _read_csv(plan.sweep_dir / "results_scene_mean.csv")
    for row in means:
        scene_means = [
            sum(v) / len(v) for (_, variant), v in per_scene.items() if variant == row["variant"]
        ]
        assert float(row["psnr_mean"]) == pytest.approx(sum(scene_means) / len(scene_means))
    assert [(m["variant"], m["scenes"], m["finished"]) for m in means] == [
        ("a", "3", "3"),
        ("b", "3", "2"),
    ]
    report = (plan.sweep_dir / "results.md").read_text()
    assert "Scenes `chair`, `lego`, `ship` (skipped: `" in report and "junk" in report
    assert "## Mean over scenes" in report and "| b | 2/3 |" in report


# ---------------------------------------------------------------------------------------
# Results from run folders (no training: metrics written by hand).


def _fake_metrics(run: Run, psnr: float, eval_max_images: int, lpips: float | None = None) -> None:
    """The files a finished run leaves: its test metrics and the sweep's record."""
    run.metrics_path.parent.mkdir(parents=True, exist_ok=True)
    metrics = {"step": run.config.max_steps, "psnr": psnr, "ssim": 0.5}
    if lpips is not None:
        metrics["lpips"] = lpips
    run.metrics_path.write_text(json.dumps(metrics))
    status = {"trained": True, "train_seconds": 1.0, "eval_max_images": eval_max_images}
    (run.run_dir / STATUS_FILE).write_text(json.dumps(status))


def _read_csv(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_results_average_over_seeds_and_plot_each_axis(tmp_path, fake_scene):
    plan = prepare(
        tmp_path / "s",
        variants=["a:", "b:use_viewdirs=false"],
        grid=["num_freqs_xyz=0,4"],
        seeds="0,1",
        data_dir=str(fake_scene),
        eval_max_images=2,
    )
    assert [r.description for r in plan.runs[:3]] == [
        "variant=a,num_freqs_xyz=0,seed=0",
        "variant=a,num_freqs_xyz=0,seed=1",
        "variant=a,num_freqs_xyz=4,seed=0",
    ]
    for i, run in enumerate(plan.runs[:-1]):
        _fake_metrics(run, psnr=20.0 + i, eval_max_images=2)
    # Evaluated on another number of test images than asked for: not finished.
    _fake_metrics(plan.runs[-1], psnr=99.0, eval_max_images=1)
    written, note = write_results(plan, "python -m jaxnerf.sweep ...")
    assert note is None
    assert {p.name for p in written if p.suffix == ".png"} == {
        "psnr_vs_variant.png",
        "psnr_vs_num_freqs_xyz.png",
    }
    runs = _read_csv(plan.sweep_dir / "results.csv")
    assert [r["finished"] for r in runs] == ["yes"] * 7 + ["no"]
    assert runs[-1]["psnr"] == ""
    summary = _read_csv(plan.sweep_dir / "results_summary.csv")
    assert [(s["variant"], s["num_freqs_xyz"], s["finished"]) for s in summary] == [
        ("a", "0", "2"),
        ("a", "4", "2"),
        ("b", "0", "2"),
        ("b", "4", "1"),
    ]
    assert float(summary[0]["psnr_mean"]) == 20.5
    assert float(summary[0]["psnr_std"]) == pytest.approx(math.sqrt(0.5))  # Sample std.
    assert summary[3]["psnr_std"] == ""
    report = (plan.sweep_dir / "results.md").read_text()
    assert "| a | 0 | 2/2 | 20.50 ± 0.71 |" in report
    assert "![psnr_vs_variant.png](psnr_vs_variant.png)" in report
    # A sweep asking for another number of test images evaluates again.
    again = prepare(
        tmp_path / "s",
        variants=["a:", "b:use_viewdirs=false"],
        grid=["num_freqs_xyz=0,4"],
        seeds="0,1",
        data_dir=str(fake_scene),
        eval_max_images=3,
    )
    assert not any(is_finished(run, again.eval_max_images) for run in again.runs)


def test_report_compares_each_setting_to_the_first_with_its_seed_noise(tmp_path, fake_scene):
    plan = prepare(
        tmp_path / "s",
        variants=["complete:", "no_vd:use_viewdirs=false", "wide:net_width=300"],
        seeds="0,1,2",
        data_dir=str(fake_scene),
        eval_max_images=2,
    )
    psnr = {"complete": [30.0, 30.2, 30.4], "no_vd": [27.0, 27.4, 27.2], "wide": [30.3]}
    for run in plan.runs:
        values = psnr[run.setting[0]]
        if run.seed < len(values):
            _fake_metrics(run, values[run.seed], 2, lpips=0.1 + 0.01 * run.seed)
    write_results(plan, "python -m jaxnerf.sweep ...")
    summary = {s["variant"]: s for s in _read_csv(plan.sweep_dir / "results_summary.csv")}
    assert float(summary["no_vd"]["lpips_mean"]) == pytest.approx(0.11)
    assert float(summary["no_vd"]["lpips_std"]) == pytest.approx(0.01)
    report = (plan.sweep_dir / "results.md").read_text()
    assert "## Differences to the first setting (variant=complete)" in report
    # no_vd: -3.0 dB, standard error sqrt(0.04/3 + 0.04/3) = 0.163; a Table 2 label, so
    # the paper's difference (27.66 - 31.01) sits beside it.
    sigma = math.sqrt(0.04 / 3 + 0.04 / 3)
    assert f"| no_vd | -3.00 ± {sigma:.2f} |" in report
    assert "| -3.35 | lower: same sign as the paper |" in report
    # One seed, +0.1 dB: the complete model's spread stands in, and it is noise.
    assert "| wide | +0.10 ± 0.23* |" in report
    assert "within seed noise" in report and "Marked *: one side has one seed" in report


# ---------------------------------------------------------------------------------------
# A tiny sweep end to end.


@pytest.fixture(scope="module")
def tiny_inputs(tmp_path_factory) -> tuple[pathlib.Path, pathlib.Path]:
    """(base flagfile, scene folder); the JAX cache goes beside them."""
    root = tmp_path_factory.mktemp("sweep_inputs")
    data_dir = scene.write_builtin_scene(
        root / "scene", image_size=16, num_train=2, num_val=1, num_test=1
    )
    base = root / "tiny.flags"
    base.write_text(TINY_BASE)
    return base, data_dir


def _plan(sweep_dir: pathlib.Path, tiny_inputs) -> Plan:
    base, data_dir = tiny_inputs
    return prepare(
        sweep_dir,
        base=str(base),
        grid=TINY_GRID,
        seeds="0",
        data_dir=str(data_dir),
        eval_max_images=1,
    )


def _run_tiny_sweep(sweep_dir: pathlib.Path, tiny_inputs) -> subprocess.CompletedProcess:
    base, data_dir = tiny_inputs
    result = _sweep_cli(
        f"--base={base}",
        *[f"--grid={spec}" for spec in TINY_GRID],
        "--seeds=0",
        f"--data_dir={data_dir}",
        f"--sweep_dir={sweep_dir}",
        "--eval_max_images=1",
        "--parallel=2",
        cache_dir=base.parent / "jax_cache",
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory, tiny_inputs) -> tuple[pathlib.Path, str]:
    """An uninterrupted 2x1 sweep: (its folder, its stdout)."""
    sweep_dir = tmp_path_factory.mktemp("sweep") / "tiny"
    return sweep_dir, _run_tiny_sweep(sweep_dir, tiny_inputs).stdout


def _metrics_only(sweep_dir: pathlib.Path) -> list[list[dict[str, str]]]:
    """Both results tables without the timing columns, which differ between equal runs."""
    tables = []
    for name in ("results.csv", "results_summary.csv"):
        rows = _read_csv(sweep_dir / name)
        tables.append(
            [{k: v for k, v in r.items() if not k.startswith(TIMING_COLUMNS)} for r in rows]
        )
    return tables


@pytest.mark.slow
def test_tiny_sweep_trains_evaluates_and_reports(finished_sweep, tiny_inputs):
    sweep_dir, stdout = finished_sweep
    plan = _plan(sweep_dir, tiny_inputs)
    assert "[1/2 " in stdout and "[2/2 " in stdout and stdout.count(": done: test PSNR") == 2
    rows = _read_csv(sweep_dir / "results.csv")
    assert [r["run"] for r in rows] == [run.name for run in plan.runs]
    assert [r["num_freqs_xyz"] for r in rows] == ["0", "2"]
    for row in rows:
        assert row["finished"] == "yes" and row["steps"] == "10" and row["seed"] == "0"
        assert math.isfinite(float(row["psnr"])) and math.isfinite(float(row["ssim"]))
        assert float(row["train_seconds"]) > 0 and float(row["rays_per_sec"]) > 0
    summary = _read_csv(sweep_dir / "results_summary.csv")
    assert [s["psnr_mean"] for s in summary] == [r["psnr"] for r in rows]
    report = (sweep_dir / "results.md").read_text()
    assert "## Mean over seeds" in report and plan.runs[1].name in report
    png = sweep_dir / "psnr_vs_num_freqs_xyz.png"
    assert png.read_bytes().startswith(b"\x89PNG")
    for run in plan.runs:
        # run.flags carried the resolved config to train exactly.
        assert Config.load(run.run_dir / "config.json") == run.config
        # One process trained and evaluated each run; the status splits its time.
        log = (run.run_dir / "train.log").read_text()
        commands = [line for line in log.splitlines() if line.startswith("# ") and " $ " in line]
        assert len(commands) == 1 and "[eval test] step 10: mean PSNR" in log, log
        assert not (run.run_dir / "eval.log").exists()
        status = json.loads((run.run_dir / STATUS_FILE).read_text())
        assert status["train_seconds"] > 0 and status["eval_seconds"] > 0
        # The evaluation's time is the one the evaluation measured itself.
        evaluated = json.loads((run.run_dir / "eval_test_10" / "metrics.json").read_text())
        assert status["eval_seconds"] == evaluated["seconds"]
        assert status["machine"]["cpu_model"] == evaluated["machine"]["cpu_model"] != ""


@pytest.mark.slow
def test_rerunning_a_finished_sweep_trains_nothing(finished_sweep, tiny_inputs):
    sweep_dir, _ = finished_sweep
    watched = [*sweep_dir.glob("*/metrics.jsonl"), *sweep_dir.glob("*/*.log")]
    before = {path: path.read_text() for path in watched}
    results_before = (sweep_dir / "results.csv").read_text()
    stdout = _run_tiny_sweep(sweep_dir, tiny_inputs).stdout
    assert stdout.count("skipped, finished (eval_test_10)") == 2
    assert "training" not in stdout and "evaluating" not in stdout
    assert {path: path.read_text() for path in watched} == before
    # The train times come from each run's sweep_run.json: even they are unchanged.
    assert (sweep_dir / "results.csv").read_text() == results_before


@pytest.mark.slow
def test_a_killed_sweep_resumes_to_the_same_results(finished_sweep, tiny_inputs, tmp_path):
    original, _ = finished_sweep
    sweep_dir = tmp_path / "tiny"
    shutil.copytree(original, sweep_dir)
    evaluating, training = _plan(sweep_dir, tiny_inputs).runs
    # Killed while evaluating: training finished, no test metrics yet.
    shutil.rmtree(evaluating.metrics_path.parent)
    # Killed while training: the step-10 row was logged but only the step-5 checkpoint
    # saved, and the sweep had not yet recorded the run as trained.
    shutil.rmtree(training.metrics_path.parent)
    shutil.rmtree(training.run_dir / "checkpoints" / "10")
    (training.run_dir / STATUS_FILE).unlink()

    stdout = _run_tiny_sweep(sweep_dir, tiny_inputs).stdout
    assert f"{evaluating.description}: evaluating" in stdout
    assert f"{training.description}: resuming training from its checkpoint" in stdout
    assert (evaluating.run_dir / "train.log").read_text().count("jaxnerf.train") == 1
    assert "checkpoints/5" in (training.run_dir / "train.log").read_text().split("Resumed from")[1]
    assert _metrics_only(sweep_dir) == _metrics_only(original)


@pytest.mark.slow
def test_without_matplotlib_the_tables_are_still_written(
    finished_sweep, tiny_inputs, tmp_path, monkeypatch
):
    original, _ = finished_sweep
    sweep_dir = tmp_path / "tiny"
    shutil.copytree(original, sweep_dir, ignore=shutil.ignore_patterns("*.png", "checkpoints"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # Makes `import matplotlib` fail.
    written, note = write_results(_plan(sweep_dir, tiny_inputs), "command")
    assert "matplotlib is not installed" in note
    assert sorted(p.name for p in written) == ["results.csv", "results.md", "results_summary.csv"]
    assert not list(sweep_dir.glob("*.png"))
    assert _metrics_only(sweep_dir) == _metrics_only(original)


@pytest.mark.slow
def test_a_sweep_stopped_by_sigterm_leaves_its_runs_resumable(tiny_inputs, tmp_path):
    """A real SIGTERM to a sweep training its two runs in parallel: the trainers save
    and stop, the sweep exits with 130 and records no stopped run as trained, so that
    the next sweep resumes them from their checkpoints (a run may finish training and
    its evaluation before the signal reaches it; not both do). (That a resumed sweep gives the
    uninterrupted tables is test_a_killed_sweep_resumes_to_the_same_results; that a
    trainer resumed after SIGTERM equals an uninterrupted one, test_faults'. Serial and
    parallel sweeps share the runner: --parallel only sizes its thread pool.)"""
    base, data_dir = tiny_inputs
    sweep_dir = tmp_path / "tiny"
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=str(base.parent / "jax_cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    args = [f"--base={base}", *[f"--grid={spec}" for spec in TINY_GRID], "--seeds=0",
            f"--data_dir={data_dir}", f"--sweep_dir={sweep_dir}", "--eval_max_images=1",
            "--parallel=2"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "jaxnerf.sweep", *args], stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, cwd=REPO_ROOT, env=env,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 240
        # Both running trainers have written their first checkpoint: stop the sweep.
        while len(list(sweep_dir.glob("*/checkpoints/5"))) < 2:
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "the sweep's runs never checkpointed"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        output, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, output
    finished = [row["finished"] == "yes" for row in _read_csv(sweep_dir / "results.csv")]
    assert output.count("stopped; re-run the sweep to resume it") == finished.count(False), output
    trained = []
    for run, done in zip(_plan(sweep_dir, tiny_inputs).runs, finished, strict=True):
        saved = [int(p.name) for p in (run.run_dir / "checkpoints").iterdir() if p.name.isdigit()]
        trained.append(json.loads((run.run_dir / STATUS_FILE).read_text())["trained"])
        # A trainer stopped by the signal saved the step it was at. One that trained its
        # 10 steps and evaluated them before the signal reached it is done (trained and
        # finished); one stopped while evaluating is not recorded as trained.
        assert trained[-1] == done, output
        assert max(saved) == 10 if done else max(saved) >= 5, (saved, output)
    assert not all(trained), output


def test_the_encoding_is_an_axis_of_any_base(tmp_path, fake_scene):
    # --grid=encoding=positional,hash on a preset: two runs that differ in the encoding
    # alone (so in their names and config hashes), each a valid config.
    plan = prepare(
        tmp_path / "s",
        base=str(REPO_ROOT / "experiments" / "blender_cpu_occupancy.flags"),
        grid=["encoding=positional,hash"],
        data_dir=str(fake_scene),
    )
    assert [run.config.encoding for run in plan.runs] == ["positional", "hash"]
    assert [run.name.split("__")[0] for run in plan.runs] == [
        "encoding=positional,seed=0",
        "encoding=hash,seed=0",
    ]
    first, second = (dataclasses.asdict(run.config) for run in plan.runs)
    assert {k for k in first if first[k] != second[k]} == {"encoding", "train_dir"}
    with pytest.raises(ConfigError, match="--encoding must be one of positional, hash"):
        prepare(tmp_path / "t", grid=["encoding=positional,grid"], data_dir=str(fake_scene))


# ---------------------------------------------------------------------------------------
# The runner's backends.


def test_a_stop_request_just_before_a_child_starts_starts_nothing(tmp_path, fake_scene):
    """The window between the sweep's own stop check and the child's start: the local
    backend refuses the start under its lock, and the run is 'not started'."""
    plan = prepare(tmp_path / "s", data_dir=str(fake_scene), eval_max_images=1)
    run = plan.runs[0]
    sweeper = Sweeper(plan)
    assert isinstance(sweeper.backend, LocalBackend)
    started = []
    real_call = sweeper.backend.call

    def call_after_a_stop(*args, **kwargs):
        sweeper._interrupt(signal.SIGTERM, None)  # Arrives after Sweeper._call's check.
        result = real_call(*args, **kwargs)
        started.append(result.started)
        return result

    sweeper.backend.call = call_after_a_stop
    assert sweeper.run_one(1, run) == "not started"
    assert started == [False]
    assert not (run.run_dir / "train.log").exists()
    assert not (run.run_dir / STATUS_FILE).exists()


def test_the_ray_backend_takes_the_runs_lock_before_writing_into_its_folder(tmp_path, fake_scene):
    """The Ray backend's driver holds the run's flock as the local backend does: where
    another process holds it, the run is 'busy' and nothing (run.flags, sweep_run.json,
    an attempt record) is written into its folder, and no task is started."""
    plan = prepare(tmp_path / "s", data_dir=str(fake_scene), eval_max_images=1)
    run = plan.runs[0]
    backend = RayBackend.__new__(RayBackend)  # No cluster: call() must not be reached.
    backend.call = lambda *args: pytest.fail("a task was started for a busy run")
    run.run_dir.mkdir(parents=True)
    other = os.open(run.run_dir / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert Sweeper(plan, backend=backend).run_one(1, run) == "busy"
    finally:
        os.close(other)
    assert sorted(p.name for p in run.run_dir.iterdir()) == [".lock"]


def test_the_ray_backend_without_ray_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # Makes `import ray` fail.
    with pytest.raises(ConfigError) as caught:
        import_ray()
    message = str(caught.value)
    assert "pip install -e '.[ray]'" in message and "\n" not in message


@pytest.mark.parametrize("version, refused", [("2.60.1", True), ("2.9.3", True),
                                              ("2.61.0", False), ("2.62.0rc1", False)])  # fmt: skip
def test_a_ray_without_token_authentication_on_every_cluster_is_refused(
    monkeypatch, version, refused
):
    """Ray before 2.61 starts clusters that anyone who reaches their ports can use: the
    sweep stops with one line naming the release it needs."""
    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(__version__=version))
    if not refused:
        assert import_ray().__version__ == version
        return
    with pytest.raises(ConfigError) as caught:
        import_ray()
    message = str(caught.value)
    assert "Ray 2.61 or later" in message and f"this is Ray {version}" in message
    assert "\n" not in message


def test_ray_resources_parse_and_name_the_flag_on_errors():
    assert parse_resources("") == {}
    assert parse_resources("gpu_a100=1, lego_data=0.5") == {"gpu_a100": 1.0, "lego_data": 0.5}
    for bad in ("gpu_a100", "x=0", "=1", "x=two"):
        with pytest.raises(ConfigError, match="--ray_resources"):
            parse_resources(bad)


def test_the_old_sweep_command_forwards_to_the_package(tmp_path, fake_scene):
    """`python -m experiments.sweep` goes on working for one release: it says where the
    sweep moved and runs `python -m jaxnerf.sweep` with the same flags."""
    old = subprocess.run(
        [sys.executable, "-m", "experiments.sweep", f"--data_dir={fake_scene}",
         f"--sweep_dir={tmp_path / 's'}", "--grid=num_freqs_xyz=0,2", "--dry_run"],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=120,
    )  # fmt: skip
    assert old.returncode == 0, old.stderr
    assert "experiments.sweep moved to jaxnerf.sweep" in old.stderr
    new = _sweep_cli(f"--data_dir={fake_scene}", f"--sweep_dir={tmp_path / 's'}",
                     "--grid=num_freqs_xyz=0,2", "--dry_run")  # fmt: skip
    assert new.returncode == 0 and old.stdout == new.stdout and "2 runs" in new.stdout


@pytest.mark.parametrize("report", ["paper_table", "findings"])
def test_the_old_report_commands_forward_to_the_package(report):
    """`python -m experiments.<report>` says where it moved and runs the package's."""
    old = subprocess.run([sys.executable, "-m", f"experiments.{report}", "--helpfull"],
                         capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)  # fmt: skip
    new = subprocess.run([sys.executable, "-m", f"jaxnerf.sweep.{report}", "--helpfull"],
                         capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)  # fmt: skip
    assert f"experiments.{report} moved to jaxnerf.sweep.{report}" in old.stderr
    assert old.returncode == new.returncode and "--sweep_dir" in new.stdout
    assert old.stdout.replace("experiments", "jaxnerf.sweep") == new.stdout.replace(
        "experiments", "jaxnerf.sweep"
    )
