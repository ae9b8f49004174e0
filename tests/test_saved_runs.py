"""A run folder written by an earlier layout of the package (tests/data/run_before_the_layout:
2 of 4 steps on an 8x8 built-in scene, a checkpoint at step 2, written before the modules
moved into subpackages) still restores, evaluates and resumes, and resuming it gives the
state an uninterrupted run of today's code reaches."""

import dataclasses
import json
import pathlib
import shutil

import jax
import numpy as np
import pytest

from jaxnerf import train as train_lib
from jaxnerf.runs import evaluation, run_folder
from jaxnerf.scenes import builtin

SAVED = pathlib.Path(__file__).parent / "data" / "run_before_the_layout"


@pytest.fixture
def saved_run(tmp_path):
    """The saved run copied into tmp_path, its config pointed at a scene written there (the
    same writer and arguments as when it was saved)."""
    scene_dir = builtin.write_builtin_scene(
        tmp_path / "scene", image_size=8, num_train=2, num_val=1, num_test=1
    )
    run = tmp_path / "run"
    shutil.copytree(SAVED, run)
    config = json.loads((run / "config.json").read_text())
    config.update(data_dir=str(scene_dir), train_dir=str(run))
    (run / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return run


@pytest.mark.slow
def test_a_run_saved_before_the_layout_restores_and_evaluates(saved_run, tmp_path):
    # Evaluated on the scene at 16x16: SSIM's window needs 11 pixels a side.
    larger = builtin.write_builtin_scene(
        tmp_path / "scene16", image_size=16, num_train=2, num_val=1, num_test=1
    )
    config, state = run_folder.restore_run(str(saved_run), data_dir=str(larger))
    assert int(state.step) == 2
    metrics = evaluation.evaluate_run(config, state, "test", lpips_weights="none")
    assert metrics["num_images"] == 1 and np.isfinite(metrics["psnr"])
    assert (saved_run / "eval_test_2" / "metrics.json").is_file()


@pytest.mark.slow
def test_resuming_it_equals_an_uninterrupted_run_of_todays_code(saved_run, tmp_path):
    config, _ = run_folder.restore_run(str(saved_run))
    resumed = train_lib.train(config)  # Steps 3 and 4, from the saved step 2.
    fresh = train_lib.train(dataclasses.replace(config, train_dir=str(tmp_path / "fresh")))
    assert int(resumed.step) == int(fresh.step) == config.max_steps == 4
    # Close rather than bit-equal: the saved steps ran on whichever CPU wrote them.
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(fresh.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_train_dir_alone_takes_its_config_json(saved_run):
    # `jaxnerf.train --train_dir=DIR` alone lays DIR's config.json beneath the flags
    # (tests/test_cli.py runs that command); for this older folder it loads whole, the
    # fields added since at their defaults.
    preset = train_lib.saved_run_config(str(saved_run), ["jaxnerf.train"])
    config, _ = run_folder.restore_run(str(saved_run))
    assert preset == dataclasses.asdict(config)
    assert train_lib.saved_run_config(str(saved_run), ["x", "--flagfile=f"]) is None
