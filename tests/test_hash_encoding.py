"""The hash encoding (jaxnerf/nerf/hash_encoding.py) against a float64 numpy reference,
its backward pass against a one-hot formulation, and training runs with --encoding=hash
(both samplers): learning, checkpoints and resuming bit for bit."""

import dataclasses
import json
import pathlib
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxnerf import mesh as mesh_app
from jaxnerf import train as train_lib
from jaxnerf.export import surfaces
from jaxnerf.nerf import field_queries, hash_encoding, model, networks
from jaxnerf.nerf.samplers import registry as samplers
from jaxnerf.runs import checkpoints, evaluation, run_folder
from jaxnerf.scenes import builtin, datasets
from jaxnerf.training import train_step
from tests.conftest import leaves_equal

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# A box of power-of-two sides, so that its cell faces are exact in float32 too.
BOX = ((-1.0, -2.0, -0.5), (1.0, 2.0, 1.5))
# Levels 2, 4, 8 and 16 with a table of 512 rows: 27 and 125 vertices are dense, 729
# and 4913 hash (with collisions).
GRID = hash_encoding.make_grid(4, 2, 9, 2, 16, BOX)


def _reference(points: np.ndarray, grid: hash_encoding.HashGrid):
    """Indices [L, 8, n] and weights [L, 8, n] by the module's definition, in float64
    and Python integers, point by point."""
    lo, hi = np.asarray(grid.box[0], np.float64), np.asarray(grid.box[1], np.float64)
    n = points.shape[0]
    indices = np.zeros((grid.num_levels, 8, n), np.int64)
    weights = np.zeros((grid.num_levels, 8, n), np.float64)
    for level, (res, offset) in enumerate(zip(grid.resolutions, grid.offsets, strict=True)):
        dense = (res + 1) ** 3 <= grid.table_size
        for p in range(n):
            unit = np.clip((points[p].astype(np.float64) - lo) / (hi - lo), 0.0, 1.0)
            scaled = unit * res
            cell = np.minimum(np.floor(scaled), res - 1).astype(np.int64)
            frac = scaled - cell
            for corner in range(8):
                d = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
                v = [int(x) for x in cell + d]
                if dense:
                    index = v[0] + v[1] * (res + 1) + v[2] * (res + 1) ** 2
                else:
                    hashed = v[0] * 1 ^ v[1] * 2654435761 ^ v[2] * 805459861
                    index = hashed % grid.table_size
                indices[level, corner, p] = offset + index
                weights[level, corner, p] = np.prod(np.where(d == 1, frac, 1.0 - frac))
    return indices, weights


def _test_points(rng: np.random.Generator) -> np.ndarray:
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])
    inside = rng.uniform(lo, hi, (40, 3))
    # On cell faces of every level: coordinates on multiples of the finest cell.
    ticks = rng.integers(0, 17, (16, 3)) / 16.0
    on_faces = lo + ticks * (hi - lo)
    # On the box's faces, edges and corners, and outside it (clamped).
    on_box = np.array([lo, hi, [lo[0], hi[1], 0.3], [0.2, lo[1], hi[2]], [hi[0], 0.0, lo[2]]])
    outside = np.array([lo - 0.7, hi + 2.0, [0.1, hi[1] + 1.0, lo[2] - 1.0]])
    return np.concatenate([inside, on_faces, on_box, outside]).astype(np.float32)


def test_indices_and_weights_match_the_float64_reference():
    assert GRID.resolutions == (2, 4, 8, 16)
    assert GRID.dense == (True, True, False, False)
    points = _test_points(np.random.default_rng(0))
    indices, weights = hash_encoding.corner_indices_and_weights(jnp.asarray(points), GRID)
    want_indices, want_weights = _reference(points, GRID)
    np.testing.assert_array_equal(np.asarray(indices), want_indices)
    np.testing.assert_allclose(np.asarray(weights), want_weights, atol=2e-6)
    assert 0 <= int(indices.min()) and int(indices.max()) < GRID.num_entries


def test_level_resolutions_grow_geometrically_to_the_finest():
    resolutions = hash_encoding.level_resolutions(16, 16, 1024)
    assert resolutions[0] == 16 and resolutions[-1] == 1024 and resolutions[5] == 64
    growth = (1024 / 16) ** (1 / 15)
    assert resolutions == tuple(int(np.floor(16 * growth**level + 1e-6)) for level in range(16))


def test_dense_levels_interpolate_a_linear_field_exactly():
    grid = hash_encoding.make_grid(2, 2, 12, 3, 9, BOX)  # 4^3 and 10^3 vertices: dense.
    assert all(grid.dense)
    lo, hi = np.asarray(BOX[0]), np.asarray(BOX[1])

    def linear(x: np.ndarray) -> np.ndarray:  # Two features, one linear function each.
        return np.stack([x @ [0.5, -1.0, 2.0] + 0.25, x @ [-1.5, 0.3, 0.7] - 1.0], axis=-1)

    rows = []
    for res in grid.resolutions:  # Each level's vertices in their dense row order.
        k, j, i = np.meshgrid(*[np.arange(res + 1)] * 3, indexing="ij")
        vertices = np.stack([i, j, k], axis=-1).reshape(-1, 3)
        rows.append(linear(lo + vertices / res * (hi - lo)))
    table = jnp.asarray(np.concatenate(rows), jnp.float32)
    points = np.random.default_rng(1).uniform(lo, hi, (200, 3)).astype(np.float32)
    features = np.asarray(hash_encoding.hash_encoding(jnp.asarray(points), table, grid))
    want = linear(points.astype(np.float64))
    for level in range(grid.num_levels):
        np.testing.assert_allclose(features[:, 2 * level : 2 * level + 2], want, atol=1e-5)


def test_custom_backward_matches_a_one_hot_formulation_with_collisions():
    grid = hash_encoding.make_grid(2, 2, 5, 2, 8, BOX)  # 27 dense rows, then 729 in 32.
    rng = np.random.default_rng(2)
    points = jnp.asarray(rng.uniform(BOX[0], BOX[1], (64, 3)), jnp.float32)
    table = jnp.asarray(rng.normal(size=(grid.num_entries, 2)), jnp.float32)
    cotangent = jnp.asarray(rng.normal(size=(64, grid.output_width)), jnp.float32)
    indices, _ = hash_encoding.corner_indices_and_weights(points, grid)
    hashed = np.asarray(indices[1]).ravel()
    assert len(np.unique(hashed)) < len(hashed)  # Colliding rows: the scatter must add.

    def fast(table, points):
        return jnp.sum(hash_encoding.hash_encoding(points, table, grid) * cotangent)

    def one_hot(table, points):
        rows, weights = hash_encoding.corner_indices_and_weights(points, grid)
        # [L, 8, n, E] -> per level and point, each row's summed weight: [L, n, E].
        mixing = jnp.sum(jax.nn.one_hot(rows, grid.num_entries) * weights[..., None], axis=1)
        features = jnp.einsum("lne,ef->nlf", mixing, table, precision="highest")
        return jnp.sum(features.reshape(64, -1) * cotangent)

    grads = jax.jit(jax.grad(fast, argnums=(0, 1)))(table, points)
    want = jax.jit(jax.grad(one_hot, argnums=(0, 1)))(table, points)
    np.testing.assert_allclose(grads[0], want[0], atol=1e-5)
    np.testing.assert_allclose(grads[1], want[1], rtol=1e-4, atol=1e-4)


# The tiny network's hash encoding: levels 4, 8, 16, 32 into tables of 1024 rows (two
# dense, two hashed).
HASH_FLAGS = {
    "encoding": "hash",
    "hash_levels": 4,
    "hash_log2_table_size": 10,
    "hash_coarsest_resolution": 4,
    "hash_finest_resolution": 32,
}
STEPS = 24


@pytest.fixture(scope="module")
def hash_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("hash")
    return builtin.write_builtin_scene(
        root / "s", image_size=16, num_train=4, num_val=1, num_test=1
    )


@pytest.fixture(scope="module", params=["hierarchical", "occupancy"])
def hash_config(request, tiny_config, hash_scene):
    cfg = dataclasses.replace(
        tiny_config, data_dir=str(hash_scene), max_steps=STEPS, print_every=1,
        checkpoint_every=STEPS, lr_init=1e-2, lr_final=1e-3, **HASH_FLAGS,
    )  # fmt: skip
    if request.param == "occupancy":  # test_occupancy_runs.py's grid, at its warm-up's end,
        # and Instant-NGP's view-direction encoding.
        cfg = dataclasses.replace(
            cfg, sampler="occupancy", viewdir_encoding="spherical_harmonics",
            pixel_centers=True, grid_resolution=16,
            grid_update_every=2, grid_update_cells=16**3 // 4,
            grid_update_occupied_cells=16**3 // 8, grid_warmup_steps=8, march_steps=64,
            samples_per_ray=12, max_samples_per_ray=16, random_background=True,
        )  # fmt: skip
    return cfg


@pytest.fixture(scope="module")
def straight_run(hash_config, tmp_path_factory):
    """(final state, train_dir) of an uninterrupted run of hash_config."""
    straight_dir = tmp_path_factory.mktemp("straight")
    state = train_lib.train(dataclasses.replace(hash_config, train_dir=str(straight_dir)))
    return state, straight_dir


@pytest.mark.slow
def test_hash_runs_learn_checkpoint_and_resume_bit_for_bit(hash_config, straight_run, tmp_path):
    straight, straight_dir = straight_run
    rows = (straight_dir / "metrics.jsonl").read_text().splitlines()
    psnr = [row["psnr"] for row in map(json.loads, rows) if "psnr" in row]
    assert len(psnr) == STEPS and np.mean(psnr[-4:]) > np.mean(psnr[:4]) + 1.0, psnr

    resumed_cfg = dataclasses.replace(hash_config, train_dir=str(tmp_path / "resumed"))
    train_lib.train(resumed_cfg, until_step=10)
    resumed = train_lib.train(resumed_cfg)
    assert int(resumed.step) == STEPS
    assert leaves_equal(resumed.params, straight.params)
    assert leaves_equal(resumed.opt_state, straight.opt_state)
    assert leaves_equal(resumed.sampler_state, straight.sampler_state)

    # The tables are parameters: trained, in the checkpoint and in its digest.
    network = next(iter(straight.params.values()))
    dir_width = 16 if hash_config.viewdir_encoding == "spherical_harmonics" else 3 + 6 * 2
    assert network["color_0_dir"]["kernel"].shape == (dir_width, networks.HASH_MLP_WIDTH)
    initial = next(iter(train_step.init_state(hash_config).params.values()))
    assert network["hash_table"].shape == (networks.hash_grid(hash_config).num_entries, 2)
    assert np.abs(initial["hash_table"]).max() <= networks.HASH_TABLE_INIT
    assert not np.array_equal(network["hash_table"], initial["hash_table"])
    checkpointer = checkpoints.Checkpointer(straight_dir)
    restored = checkpointer.restore(train_step.init_state(hash_config))
    checkpointer.close()
    assert leaves_equal(restored, straight)
    key = next(iter(straight.params))
    table = straight.params[key]["hash_table"]
    changed = dict(straight.params, **{key: dict(network, hash_table=table.at[0, 0].add(1.0))})
    assert checkpoints.state_digest(dataclasses.replace(straight, params=changed)) != (
        checkpoints.state_digest(straight)
    )


@pytest.mark.slow
def test_a_killed_hash_run_resumes_to_the_uninterrupted_result(hash_config, straight_run, tmp_path):
    # A real SIGKILL of the training process between checkpoints (every 4 steps); the
    # rerun resumes from the newest one. Resuming reads the table and its own Adam
    # moments back from the checkpoint: the result is the uninterrupted run's.
    from .test_faults import _Trainer, _write_flagfile

    if hash_config.sampler != "occupancy":
        pytest.skip("one sampler suffices: the table's checkpointing is the sampler's own")
    straight, _ = straight_run
    run_dir = tmp_path / "run"
    run_cfg = dataclasses.replace(hash_config, train_dir=str(run_dir), checkpoint_every=4)
    flagfile = _write_flagfile(tmp_path / "run.flags", run_cfg)
    first = _Trainer(flagfile, tmp_path)
    try:
        first.wait_for_line(f"step 14/{STEPS}", timeout=180)
        first.proc.send_signal(signal.SIGKILL)
    finally:
        assert first.finish() == -signal.SIGKILL
    assert (run_dir / "checkpoints" / "12").is_dir()
    second = _Trainer(flagfile, tmp_path)
    assert second.finish(timeout=180) == 0, second.output
    assert "Resumed from" in second.output
    checkpointer = checkpoints.Checkpointer(run_dir)
    final = checkpointer.restore(train_step.init_state(hash_config))
    checkpointer.close()
    assert int(final.step) == STEPS and leaves_equal(final, straight)


@pytest.mark.slow
def test_a_saved_hash_run_evaluates_and_exports_with_its_encoding(straight_run, tmp_path):
    # eval, render, mesh and the viewer restore the run from its folder (config.json and
    # the newest checkpoint) and render through model.render_image, density_at and
    # color_at with that config: they get the hash field and its trained table.
    straight, straight_dir = straight_run
    config, state = run_folder.restore_run(str(straight_dir))
    assert config.encoding == "hash" and leaves_equal(state, straight)
    metrics = evaluation.evaluate_run(config, state, max_images=1)
    assert metrics["num_images"] == 1 and metrics["psnr"] > 8.0, metrics
    network = mesh_app.surface_network(state.params, config)
    assert "hash_table" in network
    resolution = 12
    axes = np.meshgrid(*surfaces.grid_axes(config.grid_bounds, resolution), indexing="ij")
    points = jnp.asarray(np.stack(axes, -1).reshape(-1, 3), jnp.float32)
    density = np.asarray(field_queries.density_at(network, points, config.for_rendering()))
    assert np.all(np.isfinite(density)) and density.max() > density.min()
    threshold = float(0.5 * (density.min() + density.max()))
    mesh = mesh_app.export_mesh(
        config, state.params, tmp_path / "m.ply", config.grid_bounds, resolution, threshold
    )
    assert len(mesh.faces) > 0 and (tmp_path / "m.ply").stat().st_size > 0
    # Outside its box the field is empty.
    outside = jnp.asarray([[0.0, 0.0, 5.0], [-9.0, 0.0, 0.0]], jnp.float32)
    np.testing.assert_array_equal(field_queries.density_at(network, outside, config), 0.0)


@pytest.mark.slow
def test_two_devices_train_and_render_a_hash_run_like_one(hash_config, straight_run, tmp_path):
    if hash_config.sampler != "occupancy":
        pytest.skip("test_occupancy_runs.py's two-device script reads the grid")
    from .test_occupancy_runs import _TWO_DEVICES_SCRIPT
    from .test_parallel import _clean_env

    straight, _ = straight_run
    values = json.dumps(dataclasses.asdict(hash_config))
    result = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES_SCRIPT, values, str(tmp_path / "out.npz"), str(STEPS)],
        env=_clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=2"),
        capture_output=True, text=True, timeout=240, cwd=REPO_ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    flat = np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(straight.params)])
    # The devices sum the gradient in another order. The table's Adam, with Instant-NGP's
    # epsilon of 1e-15, makes even a rounding-sized gradient a step of about the learning
    # rate, so a few entries that few samples touch drift apart by a fraction of a step.
    close = np.isclose(out["params"], flat, rtol=1e-4, atol=2e-6)
    assert close.mean() > 0.99, np.flatnonzero(~close)
    np.testing.assert_allclose(out["params"], flat, rtol=0, atol=1e-3)
    np.testing.assert_array_equal(out["occupied"], straight.sampler_state.occupied)
    config = hash_config.for_compile()
    test = datasets.load_split(hash_config, "test")
    pose = test.camera_to_worlds[0]
    view = datasets.camera_rays(test.height, test.width, test.focal, pose, config)
    image = model.render_image(straight.model, view, config, config.chunk, None)
    np.testing.assert_allclose(out["rgb"], image["rgb"], atol=1e-3)


def test_the_hash_table_has_its_own_adam(tiny_config):
    cfg = dataclasses.replace(tiny_config, **HASH_FLAGS, hash_lr_mult=10.0)
    optimizer = train_step.make_optimizer(cfg)
    params = train_step.init_state(cfg).params
    grads = jax.tree.map(jnp.ones_like, params)
    updates, _ = jax.jit(optimizer.update)(grads, optimizer.init(params), params)
    # Adam's first step moves every parameter by its learning rate (the sign of -g).
    rate = float(train_step.learning_rate(0, cfg))
    np.testing.assert_allclose(updates["coarse"]["hash_table"], -10 * rate, rtol=1e-5)
    np.testing.assert_allclose(updates["coarse"]["density_0"]["kernel"], -rate, rtol=1e-5)
    # L2 on the MLPs' kernels alone: with no loss gradient, Adam's first step moves each
    # kernel entry by the rate against its sign, biases and the table not at all.
    l2 = dataclasses.replace(cfg, hash_mlp_l2=1.0)  # L2 gradients far above Adam's eps.
    optimizer = train_step.make_optimizer(l2)
    zeros = jax.tree.map(jnp.zeros_like, params)
    updates, _ = jax.jit(optimizer.update)(zeros, optimizer.init(params), params)
    kernel = params["coarse"]["density_0"]["kernel"]
    np.testing.assert_allclose(
        updates["coarse"]["density_0"]["kernel"], -rate * np.sign(kernel), rtol=1e-4
    )
    assert not np.any(updates["coarse"]["density_0"]["bias"])
    assert not np.any(updates["coarse"]["hash_table"])
    # init_state builds the state of the run's optimizer, with L2 or without.
    assert jax.tree.structure(train_step.init_state(l2).opt_state) == jax.tree.structure(
        optimizer.init(params)
    )
    # The positional encoding keeps the one plain Adam: its state is optax.adam's.
    params = train_step.init_state(tiny_config).params
    plain = train_step.make_optimizer(tiny_config).init(params)
    adam = optax.adam(lambda step: 1e-3)
    assert jax.tree.structure(plain) == jax.tree.structure(adam.init(params))


def test_mixed_precision_keeps_the_encoding_in_float32(tiny_config):
    # bfloat16 matmuls in the MLPs only: the table, the encoding and the outputs stay
    # float32, and the field differs from float32's by bfloat16's rounding alone.
    cfg = dataclasses.replace(tiny_config, sampler="occupancy", **HASH_FLAGS)
    params = samplers.init_params(jax.random.key(0), cfg)["field"]
    # A table of features far from 0, as a trained one holds (it starts within 1e-4).
    params = dict(params, hash_table=params["hash_table"] * 1e3)
    rng = np.random.default_rng(3)
    points = jnp.asarray(rng.uniform(-1.5, 1.5, (64, 1, 3)), jnp.float32)
    dirs = networks.viewdir_inputs(jnp.asarray(rng.normal(size=(64, 3)), jnp.float32), cfg)
    outputs = {}
    for mixed in (False, True):
        mlp = networks.make_mlp(dataclasses.replace(cfg, mixed_precision=mixed))
        outputs[mixed] = mlp.apply({"params": params}, points, dirs)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(outputs[True]))
    for full, mixed in zip(outputs[False], outputs[True], strict=True):
        scale = float(np.abs(full).max())
        np.testing.assert_allclose(mixed, full, atol=2e-2 * scale)
        assert not np.array_equal(mixed, full)


@pytest.mark.parametrize(
    "values, flag",
    [
        ({"encoding": "grid"}, "--encoding"),
        ({"viewdir_encoding": "sh"}, "--viewdir_encoding"),
        ({"hash_levels": 0}, "--hash_levels"),
        ({"hash_log2_table_size": 25}, "--hash_log2_table_size"),
        ({"hash_finest_resolution": 8}, "--hash_finest_resolution"),
        ({"hash_adam_beta2": 1.0}, "--hash_adam_beta1 and --hash_adam_beta2"),
        ({"hash_adam_eps": 0.0}, "--hash_lr_mult and --hash_adam_eps"),
        ({"hash_mlp_l2": -1e-6}, "--hash_mlp_l2"),
    ],
)
def test_bad_encoding_flags_name_the_flag(values, flag):
    from jaxnerf.config import Config
    from jaxnerf.errors import ConfigError

    with pytest.raises(ConfigError, match=flag):
        dataclasses.replace(Config(encoding="hash"), **values).validate()
