"""Runs of the occupancy sampler: training, its grid in checkpoints, kills and resumes,
one device against two, and evaluation and rendering with the saved grid."""

import dataclasses
import json
import pathlib
import re
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf import train as train_lib
from jaxnerf.errors import ConfigError
from jaxnerf.nerf import model
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.runs import checkpoints, evaluation, run_folder
from jaxnerf.scenes import builtin, datasets
from jaxnerf.training import train_step
from tests.conftest import leaves_equal, step_statistic_names

from .test_faults import _Trainer, _write_flagfile
from .test_parallel import _clean_env

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
MAX_STEPS = 60


@pytest.fixture(scope="module")
def occupancy_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("occupancy")
    return builtin.write_builtin_scene(
        root / "s", image_size=16, num_train=6, num_val=1, num_test=2
    )


@pytest.fixture(scope="module")
def occupancy_config(tiny_config, occupancy_scene):
    # One config for every test (they stop early with until_step and share one
    # compiled step): a grid update every 2 steps (a quarter of the cells, and some
    # occupied ones), real occupancy from step 8 on, and rays thinned to 16 samples
    # (so kills, resumes and two devices cover the visits and the thinning).
    return dataclasses.replace(
        tiny_config,
        data_dir=str(occupancy_scene),
        sampler="occupancy",
        pixel_centers=True,
        grid_resolution=16,
        grid_update_every=2,
        grid_update_cells=16**3 // 4,
        grid_update_occupied_cells=16**3 // 8,
        grid_warmup_steps=8,
        march_steps=64,
        samples_per_ray=12,
        max_samples_per_ray=16,
        random_background=True,
        density_noise=0.5,
        max_steps=MAX_STEPS,
        print_every=10,
        checkpoint_every=10,
        keep_checkpoints=MAX_STEPS // 10,
        lr_init=1e-2,
        lr_final=1e-3,
    )


@pytest.fixture(scope="module")
def reference_run(occupancy_config, tmp_path_factory):
    """An uninterrupted run to MAX_STEPS, and its train_dir."""
    train_dir = tmp_path_factory.mktemp("reference")
    cfg = dataclasses.replace(occupancy_config, train_dir=str(train_dir))
    return train_lib.train(cfg), train_dir


@pytest.mark.slow
def test_training_learns_and_the_grid_skips_empty_space(reference_run, occupancy_config):
    state, train_dir = reference_run
    rows = [json.loads(line) for line in (train_dir / "metrics.jsonl").read_text().splitlines()]
    rows = [row for row in rows if "event" not in row]
    # The progress rows: the step's statistics as the sampler declares them.
    logged = {"step", "rays_per_sec", "attempt_seconds"}
    assert set(rows[-1]) - logged == step_statistic_names(occupancy_config)
    assert rows[-1]["psnr"] > rows[0]["psnr"] + 2
    # After the warm-up the grid is thresholded: some cells are empty, rays miss them.
    assert rows[-1]["grid_occupied"] < 0.9
    assert rows[-1]["rays_empty"] > 0 and rows[-1]["samples_per_ray"] > 0
    assert bool(jnp.all(state.sampler_state.density >= 0))  # Every cell visited by now.


@pytest.mark.slow
def test_the_grid_is_in_the_checkpoint_and_its_digest(reference_run, occupancy_config):
    state, train_dir = reference_run
    checkpointer = checkpoints.Checkpointer(train_dir)
    restored = checkpointer.restore(train_step.init_state(occupancy_config))
    checkpointer.close()
    assert leaves_equal(restored.sampler_state, state.sampler_state)
    changed = dataclasses.replace(state, sampler_state=grid_lib.init_grid(16))
    assert checkpoints.state_digest(changed) != checkpoints.state_digest(state)


@pytest.mark.slow
def test_killed_occupancy_run_resumes_bit_for_bit(reference_run, occupancy_config, tmp_path):
    reference, _ = reference_run
    run_dir = tmp_path / "run"
    flagfile = _write_flagfile(
        tmp_path / "run.flags", dataclasses.replace(occupancy_config, train_dir=str(run_dir))
    )
    first = _Trainer(flagfile, tmp_path)
    try:
        first.wait_for_line(f"step 30/{MAX_STEPS}", timeout=150)
        first.proc.send_signal(signal.SIGKILL)
        assert first.finish() == -signal.SIGKILL
    finally:
        first.proc.kill()
    last = _Trainer(flagfile, tmp_path)
    assert last.finish(timeout=150) == 0, last.output
    resumed = re.search(r"Resumed from .*/checkpoints/(\d+)", last.output)
    assert resumed and 20 <= int(resumed.group(1)) < MAX_STEPS, last.output
    checkpointer = checkpoints.Checkpointer(run_dir)
    final = checkpointer.restore(train_step.init_state(occupancy_config))
    checkpointer.close()
    assert int(final.step) == MAX_STEPS
    assert leaves_equal(final.params, reference.params)
    assert leaves_equal(final.opt_state, reference.opt_state)
    assert leaves_equal(final.sampler_state, reference.sampler_state)


@pytest.mark.slow
def test_resuming_refuses_another_grouping(occupancy_config, tmp_path):
    cfg = dataclasses.replace(occupancy_config, train_dir=str(tmp_path))
    train_lib.train(cfg, until_step=1)
    changed = dataclasses.replace(cfg, group_rays=16, allow_config_change=True)
    with pytest.raises(ConfigError, match="group_rays"):
        train_lib.train(changed, until_step=2)


@pytest.mark.slow
def test_eval_and_render_use_the_saved_grid(reference_run, occupancy_config):
    from jaxnerf import render

    state, train_dir = reference_run
    config, restored = run_folder.restore_run(str(train_dir))
    result = evaluation.evaluate(
        config, restored.model, int(restored.step), "test",
        out_root=train_dir / "with_grid",
    )  # fmt: skip
    test = datasets.load_split(config, "test")
    rays = datasets.camera_rays(
        test.height, test.width, test.focal, test.camera_to_worlds[0], config
    )
    metrics_path = train_dir / "with_grid" / f"eval_test_{MAX_STEPS}" / "metrics.json"
    saved = json.loads(metrics_path.read_text())
    assert saved["samples_per_ray"] == pytest.approx(
        np.mean([row["samples_per_ray"] for row in saved["images"]])
    )
    direct = model.render_image(state.model, rays, config, config.chunk)
    assert saved["images"][0]["samples_per_ray"] == pytest.approx(np.mean(direct["samples"]))
    np.testing.assert_allclose(
        result["images"][0]["psnr"],
        float(-10 * np.log10(np.mean((np.clip(direct["rgb"], 0, 1) - test.images[0]) ** 2))),
        rtol=1e-3,
    )
    # An empty grid renders the background only: the saved grid is what shaped the image.
    empty = dataclasses.replace(
        state.sampler_state, occupied=jnp.zeros_like(state.sampler_state.occupied)
    )
    blank = model.render_image(model.TrainedModel(state.params, empty), rays, config, config.chunk)
    assert float(blank["acc"].max()) == 0.0 and float(direct["acc"].max()) > 0.5
    assert int(blank["samples"].max()) == 0 and int(direct["samples"].max()) > 0
    # The grid of the run, not a fresh one: a fresh grid has every cell occupied.
    fresh = model.render_image(
        model.TrainedModel(state.params, grid_lib.init_grid(16)), rays, config, config.chunk
    )
    assert fresh["samples"].sum() > direct["samples"].sum()
    with pytest.raises(ValueError, match="grid"):
        model.render_image(model.TrainedModel(state.params), rays, config)

    out = render.render_path(
        config, restored.model, int(restored.step), num_frames=2,
        out_root=train_dir / "frames",
    )  # fmt: skip
    assert (out / "rgb.gif").is_file() and (out / "acc_001.png").is_file()


_TWO_DEVICES_SCRIPT = """
import json, sys
import jax, numpy as np
from jaxnerf import devices
from jaxnerf.nerf import model
from jaxnerf.scenes import datasets
from jaxnerf.training import ray_store, train_step
from jaxnerf.config import Config

data_cfg = Config(**json.loads(sys.argv[1]))
cfg, steps = data_cfg.for_compile(), int(sys.argv[3])
assert len(jax.devices()) == 2, jax.devices()
mesh = devices.device_mesh()
store_rays, store_pixels, layout, _ = ray_store.load_train_rays(data_cfg, mesh)
state = devices.replicate(train_step.init_state(cfg), mesh)
for _ in range(steps):
    state, stats = train_step.train_step(state, store_rays, store_pixels, cfg, layout)
flat = lambda tree: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])
test = datasets.load_split(data_cfg, "test")
rays = datasets.camera_rays(test.height, test.width, test.focal, test.camera_to_worlds[0], cfg)
image = model.render_image(state.model, rays, cfg, data_cfg.chunk, mesh)
grid = state.sampler_state
np.savez(sys.argv[2], params=flat(state.params), grid=np.asarray(grid.density),
         occupied=np.asarray(grid.occupied), rgb=image["rgb"], samples=image["samples"])
"""


@pytest.mark.slow
def test_two_devices_train_and_render_like_one(reference_run, occupancy_config, tmp_path):
    steps = 10  # Past the warm-up: the grid has been thresholded.
    _, train_dir = reference_run
    checkpointer = checkpoints.Checkpointer(train_dir)
    state = checkpointer.restore(train_step.init_state(occupancy_config), step=steps)
    checkpointer.close()

    env = _clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    values = json.dumps(dataclasses.asdict(occupancy_config))
    result = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES_SCRIPT, values, str(tmp_path / "out.npz"), str(steps)],
        env=env, capture_output=True, text=True, timeout=240, cwd=REPO_ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    flat = np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(state.params)])
    np.testing.assert_allclose(out["params"], flat, rtol=1e-4, atol=2e-6)
    np.testing.assert_allclose(out["grid"], state.sampler_state.density, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(out["occupied"], state.sampler_state.occupied)
    config = occupancy_config.for_compile()
    test = datasets.load_split(occupancy_config, "test")
    test_rays = datasets.camera_rays(
        test.height, test.width, test.focal, test.camera_to_worlds[0], config
    )
    image = model.render_image(state.model, test_rays, config, config.chunk, None)
    np.testing.assert_allclose(out["rgb"], image["rgb"], atol=1e-5)
    np.testing.assert_array_equal(out["samples"], image["samples"])


def test_hierarchical_checkpoints_keep_the_layout_without_a_grid(tiny_config, tmp_path):
    """Checkpoints of the hierarchical sampler hold step, params and opt_state only, as
    before the grid existed, so older runs still restore (and restoring the old tree
    from a new checkpoint works)."""
    import orbax.checkpoint as ocp

    state = train_step.init_state(tiny_config)
    assert state.sampler_state is None
    checkpointer = checkpoints.Checkpointer(tmp_path, writer=True)
    checkpointer.save(state)
    checkpointer.close()
    old_layout = {"step": state.step, "params": state.params, "opt_state": state.opt_state}
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, old_layout)
    manager = ocp.CheckpointManager(tmp_path / "checkpoints")
    restored = manager.restore(0, args=ocp.args.StandardRestore(abstract))
    manager.close()
    assert leaves_equal(restored, old_layout)
