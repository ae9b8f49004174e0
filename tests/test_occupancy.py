"""The occupancy sampler: grid updates, marching, compaction and compositing, against
dense quadrature and closed forms."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf import ray_marching, sampling, volume_rendering
from jaxnerf.nerf.rays import Rays, unit_vectors
from jaxnerf.nerf.samplers import occupancy
from jaxnerf.training import train_step

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
NO_DRAWS = ray_marching.MarchDraws()


# The march compiled as one program (op by op it compiles dozens of tiny ones).
march = jax.jit(ray_marching.march, static_argnames="config")


def _step_distances(marched: ray_marching.Marched) -> jnp.ndarray:
    """[batch, num_steps] float32: the distance of every step of the march, kept or not."""
    num_steps = marched.keep.shape[1]
    return sampling.march_distances(marched.t_start, marched.step_t, num_steps, marched.offset)


def _config(**changes):
    values = dict(
        sampler="occupancy",
        grid_box="1",
        grid_resolution=4,
        march_steps=40,
        samples_per_ray=64,
        near=0.5,
        far=6.0,
        white_background=False,
    )
    values.update(changes)
    return Config(**values).validate()


def _rays(num_rays, seed=0):
    """Rays from a sphere of radius 3 towards points near the origin."""
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(num_rays, 3))
    origins = 3.0 * origins / np.linalg.norm(origins, axis=-1, keepdims=True)
    targets = rng.uniform(-0.6, 0.6, size=(num_rays, 3))
    # Not unit length, as camera rays are not: t is then not the world distance.
    directions = (targets - origins) / rng.uniform(2.0, 4.0, size=(num_rays, 1))
    directions = jnp.asarray(directions, jnp.float32)
    return Rays(jnp.asarray(origins, jnp.float32), directions, unit_vectors(directions))


def _analytic_field(theta, rays, density_scale=1.0):
    """A smooth field with parameters theta: density and colour from sines of the point."""

    def field(ray_index, t):
        rows = jnp.minimum(ray_index, rays.origins.shape[0] - 1)
        points = rays.origins[rows] + t[:, None] * rays.directions[rows]
        features = jnp.sin(points @ theta["w"] + theta["b"])
        raw_density = density_scale * (4.0 * features[:, 0] + 2.0)
        rgb = jax.nn.sigmoid(features[:, 1:4] + rays.viewdirs[rows])
        return rgb, raw_density

    return field


def _theta():
    rng = np.random.default_rng(1)
    return {
        "w": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
        "b": jnp.asarray(rng.normal(size=(4,)), jnp.float32),
    }


def _dense_reference(theta, rays, marched, config):
    """Dense quadrature of the same march: every step inside the box and [near, far]."""
    field = _analytic_field(theta, rays)
    marched_t = _step_distances(marched)
    batch, steps = marched_t.shape
    rows = jnp.repeat(jnp.arange(batch), steps)
    rgb, raw = field(rows, marched_t.reshape(-1))
    inside = marched.keep  # All cells occupied: keep is "inside the interval".
    density = jnp.where(inside, jax.nn.relu(raw.reshape(batch, steps)), 0.0)
    # One extra step of zero density makes every real step's interval one step long
    # (volume_render treats the last interval as infinite).
    step_t = marched_t[:, -1:] - marched_t[:, -2:-1]
    t_vals = jnp.concatenate([marched_t, marched_t[:, -1:] + step_t], axis=-1)
    density = jnp.concatenate([density, jnp.zeros((batch, 1))], axis=-1)
    rgb = jnp.concatenate([rgb.reshape(batch, steps, 3), jnp.zeros((batch, 1, 3))], axis=1)
    return volume_rendering.volume_render(rgb, density, t_vals, rays.directions, False)


@pytest.mark.slow
def test_all_occupied_march_equals_dense_quadrature_forward_and_gradients():
    config = _config()
    rays = _rays(48)
    occupied = jnp.ones((4**3,), bool)
    jitter = jax.random.uniform(jax.random.key(3), (48,))
    marched = march(rays, occupied, config, jitter)
    assert bool(jnp.any(marched.keep)) and not bool(jnp.all(marched.keep))

    def dense(theta):
        result = _dense_reference(theta, rays, marched, config)
        return result.rgb, result.acc

    def packed(theta, compaction, piece=0):
        cfg = dataclasses.replace(config, compaction=compaction, train_piece_samples=piece)
        result = ray_marching.train_pass(
            _analytic_field(theta, rays), rays, occupied, cfg, ray_marching.MarchDraws(jitter)
        )
        return result.rgb, result.acc, result.fits

    theta = _theta()
    dense_rgb, dense_acc = jax.jit(dense)(theta)
    assert float(dense_acc.max()) > 0.5  # Some rays gather real opacity.
    # Pieces of 256 slots of the 3072: the used slots end in the 5th piece, the 7 after
    # it are skipped forward and backward.
    assert 4 * 256 < int(jnp.sum(marched.keep)) <= 5 * 256
    for compaction, piece in (("packed", 0), ("per_ray", 0), ("packed", 256)):
        rgb, acc, fits = jax.jit(packed, static_argnums=(1, 2))(theta, compaction, piece)
        assert bool(jnp.all(fits))
        np.testing.assert_allclose(rgb, dense_rgb, atol=2e-5)
        np.testing.assert_allclose(acc, dense_acc, atol=2e-5)

        def loss_dense(theta):
            rgb, acc = dense(theta)
            return jnp.sum(rgb**2) + jnp.sum(acc)

        def loss_packed(theta, compaction=compaction, piece=piece):
            rgb, acc, _ = packed(theta, compaction, piece)
            return jnp.sum(rgb**2) + jnp.sum(acc)

        if compaction == "per_ray":  # The same compositor: its gradients are checked once.
            continue
        grads_dense = jax.jit(jax.grad(loss_dense))(theta)
        grads_packed = jax.jit(jax.grad(loss_packed))(theta)
        for key in theta:
            np.testing.assert_allclose(grads_packed[key], grads_dense[key], rtol=1e-4, atol=1e-4)


@pytest.mark.slow
def test_render_rounds_equal_one_pass_up_to_early_termination():
    config = _config()
    rays = _rays(40, seed=2)
    occupied = jnp.ones((4**3,), bool)
    field = _analytic_field(_theta(), rays, density_scale=10.0)
    whole = jax.jit(lambda: ray_marching.train_pass(field, rays, occupied, config, NO_DRAWS))()
    # Small windows and budgets force many rounds, rays waiting for room.
    rounds = jax.jit(
        lambda: ray_marching.render_rounds(
            field, rays, occupied, config, window=3, round_samples=16
        )
    )()
    # Evaluated 4 slots at a time up to each round's last used one: the same render
    # (up to how XLA fuses the field's arithmetic).
    pieces = jax.jit(
        lambda: ray_marching.render_rounds(
            field, rays, occupied, config, window=3, round_samples=16, piece_samples=4
        )
    )()
    for name in ("rgb", "acc", "depth"):
        np.testing.assert_allclose(getattr(pieces, name), getattr(rounds, name), atol=1e-6)
    np.testing.assert_array_equal(pieces.num_samples, rounds.num_samples)
    stop = ray_marching.EARLY_STOP_TRANSMITTANCE
    np.testing.assert_allclose(rounds.acc, whole.acc, atol=2 * stop)
    np.testing.assert_allclose(rounds.rgb, whole.rgb, atol=2 * stop)
    # Rays stop early: fewer evaluations than kept steps where the ray turned opaque.
    opaque = np.asarray(whole.acc) > 1 - stop
    assert opaque.any()
    assert np.all(np.asarray(rounds.num_samples)[opaque] < np.asarray(whole.num_kept)[opaque])
    assert np.all(rounds.num_samples <= rounds.num_kept)


@pytest.mark.slow
def test_thinned_renders_equal_a_training_pass_thinned_at_the_middle_of_each_stride():
    # The grid held all-occupied and every ray cut to 5 samples (Table 2's "no
    # hierarchical" row on this sampler): a render equals the training quadrature at
    # phase 0.5 with no jitter, up to early termination, and evaluates no more.
    config = _config(max_samples_per_ray=5, render_max_samples_per_ray=5)
    rays = _rays(40, seed=3)
    occupied = jnp.ones((4**3,), bool)
    field = _analytic_field(_theta(), rays, density_scale=0.5)
    thinned = jax.jit(lambda: ray_marching.train_pass(field, rays, occupied, config, NO_DRAWS))()
    render = jax.jit(
        lambda c: ray_marching.render_rounds(field, rays, occupied, c, window=3, round_samples=16),
        static_argnums=0,
    )
    rounds = render(config)
    stop = ray_marching.EARLY_STOP_TRANSMITTANCE
    np.testing.assert_allclose(rounds.rgb, thinned.rgb, atol=2 * stop)
    np.testing.assert_allclose(rounds.acc, thinned.acc, atol=2 * stop)
    assert np.all(np.asarray(rounds.num_samples) <= 5)
    # Unthinned, the same rays evaluate many more steps and composite another image.
    dense = render(dataclasses.replace(config, render_max_samples_per_ray=0))
    assert np.max(dense.num_samples) > 5
    assert np.max(np.abs(np.asarray(dense.rgb) - np.asarray(rounds.rgb))) > 1e-3


@pytest.mark.slow
def test_pieces_evaluate_the_used_slots_and_no_piece_past_them():
    # 5 used slots of 16, pieces of 3 (the last one padded): slots 0-5 are evaluated,
    # 6-15 left at zero.
    valid = jnp.arange(16) < 5
    ray_index = jnp.where(valid, jnp.arange(16) // 2, 16)
    t = jnp.arange(16, dtype=jnp.float32) + 1.0

    def field(ray_index, t):
        return jnp.stack([t, 2 * t, ray_index.astype(jnp.float32)], -1), -t

    rgb, raw = jax.jit(lambda: ray_marching.evaluate_in_pieces(field, ray_index, t, valid, 3))()
    expected_rgb, expected_raw = field(ray_index, t)
    assert rgb.shape == (16, 3) and raw.shape == (16,)
    evaluated = np.arange(16) < 6
    np.testing.assert_array_equal(rgb[evaluated], expected_rgb[evaluated])
    np.testing.assert_array_equal(raw[evaluated], expected_raw[evaluated])
    assert not np.any(rgb[~evaluated]) and not np.any(raw[~evaluated])


@pytest.mark.slow
def test_one_occupied_cell_holds_every_sample_and_a_slab_gives_the_closed_form():
    # Box [-1, 1]^3 in 4^3 cells of side 0.5: occupy cell (1, 2, 1), x in [-0.5, 0],
    # y in [0, 0.5], z in [-0.5, 0].
    config = _config(march_steps=400, samples_per_ray=64)
    occupied = jnp.zeros((4, 4, 4), bool).at[1, 2, 1].set(True).reshape(-1)
    # Rays along +x through the cell at several (y, z) inside it, and one that misses.
    ys, zs = [0.1, 0.25, 0.4, 0.25], [-0.4, -0.25, -0.1, 0.3]
    origins = jnp.asarray([[-3.0, y, z] for y, z in zip(ys, zs, strict=True)], jnp.float32)
    directions = jnp.asarray([[2.0, 0.0, 0.0]] * 4, jnp.float32)
    rays = Rays(origins, directions, unit_vectors(directions))
    sigma = 3.0

    def slab(ray_index, t):
        return jnp.full((t.shape[0], 3), 0.5), jnp.full(t.shape, sigma)

    jitter = jax.random.uniform(jax.random.key(0), (4,))
    result = jax.jit(
        lambda: ray_marching.train_pass(
            slab, rays, occupied, config, ray_marching.MarchDraws(jitter)
        )
    )()
    # The samples train_pass evaluated: the same march and pack, outside it.
    marched = march(rays, occupied, config, jitter)
    pack = jax.jit(sampling.pack_samples, static_argnums=1)(marched.keep, 4 * 64)
    used = np.asarray(pack.valid)
    rows = np.minimum(np.asarray(pack.ray_index), 3)[used]
    t = np.asarray(_step_distances(marched))[rows, np.asarray(pack.step_index)[used]]
    inside = np.asarray(origins)[rows] + t[:, None] * np.asarray(directions)[rows]
    assert len(inside) > 0
    assert np.all((inside[:, 0] >= -0.5) & (inside[:, 0] <= 0.0))
    assert np.all((inside[:, 1] >= 0.0) & (inside[:, 1] <= 0.5))
    assert np.all((inside[:, 2] >= -0.5) & (inside[:, 2] <= 0.0))
    np.testing.assert_array_equal(result.num_samples, np.bincount(rows, minlength=4))
    step = grid_lib.march_step(BOX, config.march_steps)
    counts = np.asarray(result.num_samples)
    # Closed form over the steps taken, and over the cell's true chord of 0.5.
    np.testing.assert_allclose(result.acc, 1 - np.exp(-sigma * counts * step), rtol=1e-5)
    for acc, count in zip(np.asarray(result.acc)[:3], counts[:3], strict=True):
        assert abs(count * step - 0.5) <= step + 1e-6
        assert abs(acc - (1 - math.exp(-sigma * 0.5))) <= sigma * step
    assert counts[3] == 0 and float(result.acc[3]) == 0.0


@pytest.mark.slow
def test_grid_update_marks_the_cells_of_a_known_density_field():
    resolution = 16
    radius = 0.5

    def ball(points):
        return jnp.where(jnp.linalg.norm(points, axis=-1) < radius, 50.0, 0.0)

    update_grid = jax.jit(grid_lib.update_grid, static_argnums=(1, 4))
    schedule = grid_lib.GridUpdate(BOX, 0.9, resolution**3 // 4)
    grid = grid_lib.init_grid(resolution).density
    key = jax.random.key(0)
    for update in range(4):  # Four updates visit every cell once.
        grid = update_grid(grid, ball, jax.random.fold_in(key, update), update, schedule)
    assert bool(jnp.all(grid >= 0))  # Every cell visited.
    step = grid_lib.march_step(BOX, 256)
    occupied = grid_lib.occupied_cells(grid, step, 0.01)
    occupied = np.asarray(occupied).reshape((resolution,) * 3)
    # Cell corners' distances from the centre decide which cells must be in or out.
    edges = np.linspace(-1, 1, resolution + 1)
    centre = (edges[:-1] + edges[1:]) / 2
    half_diagonal = math.sqrt(3) * (edges[1] - edges[0]) / 2
    centres = np.stack(np.meshgrid(centre, centre, centre, indexing="ij"), -1)
    distance = np.linalg.norm(centres, axis=-1)
    assert np.all(occupied[distance + half_diagonal < radius])
    assert not np.any(occupied[distance - half_diagonal > radius])
    assert occupied.mean() < 0.2

    # Decay: where the field empties, a cell keeps decay * its old density per visit,
    # and falls under the cut; the new matter is marked.
    centre_moved = jnp.asarray([0.6, 0.6, 0.6])

    def moved(points):
        return jnp.where(jnp.linalg.norm(points - centre_moved, axis=-1) < 0.3, 50.0, 0.0)

    decayed = grid
    for update in range(4):
        decayed = update_grid(decayed, moved, key, update, schedule)
    old_only = (distance + half_diagonal < radius) & (
        np.linalg.norm(centres - 0.6, axis=-1) - half_diagonal > 0.3
    )
    np.testing.assert_allclose(np.asarray(decayed)[old_only], 0.9 * np.asarray(grid)[old_only])
    for update in range(4, 4 * 60):
        decayed = update_grid(decayed, moved, key, update, schedule)
    now = np.asarray(grid_lib.occupied_cells(decayed, step, 0.01)).reshape(occupied.shape)
    assert not np.any(now[old_only]) and np.any(now)


@pytest.mark.slow
def test_unvisited_cells_and_the_warm_up_count_as_occupied(tiny_config):
    grid = grid_lib.init_grid(8)
    assert bool(jnp.all(grid.occupied))
    density = grid.density.at[0, 0, 0].set(0.0)
    occupied = grid_lib.occupied_cells(density, 0.01, 0.01)
    assert not bool(occupied[0]) and bool(jnp.all(occupied[1:]))

    # updated_grid: no update inside the warm-up (every cell stays occupied, whatever
    # the network says); the first, at its end, visits every cell; later ones on
    # the update steps only, the sweep's share of the cells.
    config = dataclasses.replace(
        tiny_config, sampler="occupancy", grid_resolution=8, grid_update_every=4,
        grid_update_cells=8**3 // 4, grid_warmup_steps=7,
    )  # fmt: skip
    assert occupancy.first_grid_update(config) == 8
    state = train_step.init_state(config)
    key = jax.random.key(0)
    updated_grid = jax.jit(occupancy.updated_grid, static_argnums=4)
    threshold = functools.partial(
        grid_lib.occupied_cells,
        step_size=grid_lib.march_step(config.grid_bounds, config.march_steps),
        threshold=config.grid_threshold,
    )
    for step in (3, 4):
        same = updated_grid(state.sampler_state, state.params, jnp.asarray(step), key, config)
        assert bool(jnp.all(same.density == grid_lib.UNVISITED)) and bool(jnp.all(same.occupied))
    first = updated_grid(state.sampler_state, state.params, jnp.asarray(8), key, config)
    assert bool(jnp.all(first.density >= 0))
    np.testing.assert_array_equal(first.occupied.reshape(-1), threshold(first.density))
    assert not bool(jnp.all(first.occupied))  # The untrained network leaves cells empty.
    unchanged = updated_grid(first, state.params, jnp.asarray(9), key, config)
    assert all(jax.tree.leaves(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), unchanged, first)))
    later = updated_grid(first, state.params, jnp.asarray(12), key, config)
    changed = int(jnp.sum(later.density != first.density))
    assert 0 < changed <= config.grid_update_cells
    np.testing.assert_array_equal(later.occupied.reshape(-1), threshold(later.density))


def test_visit_order_covers_every_cell_once_per_cycle():
    for num_cells, per_update in [(4096, 512), (1000, 300)]:
        cycle = -(-num_cells // per_update)
        visited = np.concatenate(
            [grid_lib.visit_order(jnp.asarray(u), per_update, num_cells) for u in range(cycle)]
        )
        assert set(visited.tolist()) == set(range(num_cells))


@pytest.mark.slow
def test_occupied_visits_pick_distinct_candidates_evenly():
    pick = jax.jit(grid_lib.occupied_visits, static_argnums=1)
    for num_cells in (512, 1000):  # Scrambled (a power of two) and plain order.
        candidates = np.asarray(jax.random.bernoulli(jax.random.key(num_cells), 0.3, (num_cells,)))
        chosen = set(np.flatnonzero(candidates).tolist())
        cells = np.asarray(pick(jnp.asarray(candidates), 40, jax.random.key(1)))
        assert len(set(cells.tolist())) == 40 and set(cells.tolist()) <= chosen
        # More slots than candidates: every candidate once, the rest past the end.
        cells = np.asarray(pick(jnp.asarray(candidates), len(chosen) + 7, jax.random.key(2)))
        assert set(cells[: len(chosen)].tolist()) == chosen
        assert np.all(cells[len(chosen) :] == num_cells)
        # From random places: over updates every candidate is picked, about equally.
        counts = np.zeros(num_cells, int)
        for update in range(200):
            cells = pick(jnp.asarray(candidates), 20, jax.random.key(update))
            np.add.at(counts, np.asarray(cells), 1)
        expected = 200 * 20 / len(chosen)
        assert counts[~candidates].sum() == 0
        assert expected / 3 < counts[candidates].min() and counts[candidates].max() < 3 * expected


@pytest.mark.slow
def test_grid_update_also_visits_occupied_cells_once_each():
    resolution, num_cells = 8, 512
    old = jax.random.uniform(jax.random.key(0), (resolution,) * 3, minval=1.0, maxval=2.0)
    occupied = old > 1.5
    update_grid = jax.jit(grid_lib.update_grid, static_argnums=(1, 4))

    def empty(points):
        return jnp.zeros(points.shape[:1])

    block = set(np.asarray(grid_lib.visit_order(jnp.asarray(3), 32, num_cells)).tolist())
    occupied_flat = np.asarray(occupied).reshape(-1)
    for extra in (64, num_cells):
        new = update_grid(
            old, empty, jax.random.key(1), 3, grid_lib.GridUpdate(BOX, 0.9, 32, extra), occupied
        )
        changed = np.asarray(new != old).reshape(-1)
        visited = set(np.flatnonzero(changed).tolist())
        # The sweep's block, plus occupied cells outside it: `extra` of them, or all.
        others = visited - block
        assert block <= visited and all(occupied_flat[cell] for cell in others)
        outside = {c for c in np.flatnonzero(occupied_flat).tolist() if c not in block}
        assert len(others) == min(extra, len(outside))
        # Each visited once: decayed once, not twice.
        np.testing.assert_allclose(
            np.asarray(new).reshape(-1)[changed], 0.9 * np.asarray(old).reshape(-1)[changed]
        )
    with pytest.raises(ValueError, match="occupancy"):
        grid_lib.update_grid(old, empty, jax.random.key(1), 3, grid_lib.GridUpdate(BOX, 0.9, 32, 8))


@pytest.mark.slow
def test_ray_box_interval_matches_a_brute_force_march():
    rays = _rays(64, seed=5)
    t_enter, t_exit = grid_lib.ray_box_interval(rays.origins, rays.directions, BOX)
    t = np.linspace(0, 12, 120001)
    origins, directions = np.asarray(rays.origins), np.asarray(rays.directions)
    points = origins[:, None] + t[None, :, None] * directions[:, None]
    inside = np.all(np.abs(points) <= 1.0, axis=-1)
    for i in range(64):
        hits = t[inside[i]]
        if hits.size == 0:
            assert float(t_enter[i]) >= float(t_exit[i]) - 1e-3
        else:
            assert abs(hits[0] - float(t_enter[i])) < 2e-4
            assert abs(hits[-1] - float(t_exit[i])) < 2e-4


def test_packing_keeps_whole_rays_in_order():
    keep = jnp.asarray([[1, 0, 1, 1], [0, 0, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1], [0, 1, 0, 0]], bool)
    pack = jax.jit(sampling.pack_samples, static_argnums=1)(keep, 6)
    # Rays 0 (3), 1 (0), 2 (2) fit in 6; ray 3 (4) does not, and then ray 4 neither.
    np.testing.assert_array_equal(pack.ray_fits, [True, True, True, False, False])
    np.testing.assert_array_equal(pack.ray_index, [0, 0, 0, 2, 2, 5])
    np.testing.assert_array_equal(pack.step_index, [0, 2, 3, 0, 1, 0])
    np.testing.assert_array_equal(pack.valid, [True] * 5 + [False])
    per_ray = jax.jit(sampling.first_samples_per_ray, static_argnums=1)(keep, 2)
    np.testing.assert_array_equal(per_ray.ray_fits, [False, True, True, False, True])
    np.testing.assert_array_equal(
        per_ray.step_index.reshape(5, 2), [[0, 2], [0, 0], [0, 1], [0, 1], [1, 0]]
    )
    np.testing.assert_array_equal(
        per_ray.valid.reshape(5, 2), [[1, 1], [0, 0], [1, 1], [1, 1], [1, 0]]
    )


def test_thinning_partitions_each_rays_kept_steps_by_phase():
    rng = np.random.default_rng(3)
    keep = jnp.asarray(rng.uniform(size=(6, 50)) < [[0.0], [0.05], [0.3], [0.5], [0.9], [1.0]])
    counts = np.asarray(jnp.sum(keep, axis=-1))
    cap = 7
    strides = np.maximum(1, -(-counts // cap))
    chosen_per_phase = []
    thin_kept_steps = jax.jit(sampling.thin_kept_steps, static_argnums=1)
    for offset in range(int(strides.max())):
        # The phase draw that picks this offset on every ray that has it.
        phase = jnp.asarray(np.minimum((offset + 0.5) / strides, 0.999), jnp.float32)
        chosen, stride = thin_kept_steps(keep, cap, phase)
        np.testing.assert_array_equal(stride, strides)
        chosen = np.asarray(chosen)
        assert not np.any(chosen & ~np.asarray(keep))
        assert np.all(chosen.sum(axis=-1) <= cap)
        chosen_per_phase.append(np.where((offset < strides)[:, None], chosen, False))
    # The s phases of a ray split its kept steps: each is chosen by exactly one, so a
    # uniform phase keeps n / s of them on average and s step lengths each sum to n.
    np.testing.assert_array_equal(np.sum(chosen_per_phase, axis=0), np.asarray(keep))
    # Rays within the cap keep every step.
    within = counts <= cap
    default, _ = thin_kept_steps(keep, cap, None)
    np.testing.assert_array_equal(np.asarray(default)[within], np.asarray(keep)[within])


@pytest.mark.slow
def test_thinned_march_of_a_constant_slab_keeps_its_opacity_on_average():
    # All cells occupied: a ray's kept steps are its chord of the box. With constant
    # density, thinning to every s-th step of s step lengths keeps the optical depth
    # exactly when s divides the count, and on average over the phases always.
    config = _config(march_steps=200, samples_per_ray=200, max_samples_per_ray=9)
    unthinned = dataclasses.replace(config, max_samples_per_ray=0)
    occupied = jnp.ones((4**3,), bool)
    rays = _rays(8)
    sigma = 0.7

    def slab(ray_index, t):
        return jnp.full((t.shape[0], 3), 0.5), jnp.full(t.shape, sigma)

    jitter = jax.random.uniform(jax.random.key(0), (8,))
    run = jax.jit(
        lambda c, phase: ray_marching.train_pass(
            slab, rays, occupied, c, ray_marching.MarchDraws(jitter, phase=phase)
        ),
        static_argnums=0,
    )
    dense = run(unthinned, None)
    assert np.all(dense.fits)
    counts = np.asarray(dense.num_kept)
    strides = -(-counts // 9)
    assert np.all(strides > 1)  # Every chord is longer than the cap.
    depth = -np.log1p(-np.asarray(dense.acc, np.float64))
    np.testing.assert_allclose(depth, sigma * counts * grid_lib.march_step(BOX, 200), rtol=1e-4)
    depths = []
    for offset in range(int(strides.max())):
        phase = jnp.asarray(np.minimum((offset + 0.5) / strides, 0.999), jnp.float32)
        thinned = run(config, phase)
        assert np.all(np.asarray(thinned.num_samples) <= 9) and np.all(thinned.fits)
        taken = np.asarray(thinned.num_samples)
        np.testing.assert_array_equal(taken, -(-(counts - offset) // strides))
        depths.append(-np.log1p(-np.asarray(thinned.acc, np.float64)))
    depths = np.asarray(depths)
    for ray in range(8):
        per_phase = depths[: strides[ray], ray]
        np.testing.assert_allclose(per_phase.mean(), depth[ray], rtol=1e-4)
        if counts[ray] % strides[ray] == 0:
            np.testing.assert_allclose(per_phase, depth[ray], rtol=1e-4)


def test_segmented_cumsum_restarts_at_every_ray():
    values = jnp.asarray([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    ids = jnp.asarray([0, 0, 2, 2, 2, 3])
    np.testing.assert_allclose(
        jax.jit(volume_rendering.segmented_cumsum)(values, ids), [1, 3, 3, 7, 12, 6]
    )


def test_segmented_cumsum_gradient_is_the_within_segment_suffix_sum():
    # The written-out VJP against the transpose of the sum as a matrix: entry (i, j)
    # is 1 when j <= i in i's segment.
    ids = jnp.asarray([0, 0, 0, 1, 3, 3, 3, 3, 5], jnp.int32)
    same = np.asarray(ids)[:, None] == np.asarray(ids)[None, :]
    matrix = jnp.asarray(same & np.tri(len(ids), dtype=bool), jnp.float32)
    values = jax.random.normal(jax.random.PRNGKey(0), (len(ids),))
    cotangent = jax.random.normal(jax.random.PRNGKey(1), (len(ids),))

    @jax.jit  # One program: op by op, each of the scan's slices and pads compiles alone.
    def sums_and_vjp(values, cotangent):
        out, vjp = jax.vjp(lambda v: volume_rendering.segmented_cumsum(v, ids), values)
        return out, vjp(cotangent)[0]

    out, gradient = sums_and_vjp(values, cotangent)
    np.testing.assert_allclose(out, matrix @ values, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(gradient, matrix.T @ cotangent, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(
    "changes, flag",
    [
        ({"sampler": "grid"}, "--sampler"),
        ({"compaction": "sorted"}, "--compaction"),
        ({"grid_box": "1,2,3"}, "--grid_box"),
        ({"grid_box": "1,1,1,0,2,2"}, "--grid_box"),
        ({"grid_box": "-2"}, "--grid_box"),
        ({"grid_resolution": 0}, "--grid_resolution"),
        ({"grid_decay": 1.5}, "--grid_decay"),
        ({"grid_threshold": 0.0}, "--grid_threshold"),
        ({"samples_per_ray": 0}, "--samples_per_ray"),
        ({"march_steps": 0}, "--march_steps"),
        ({"max_samples_per_ray": -1}, "--max_samples_per_ray"),
    ],
)
def test_bad_occupancy_flags_are_refused(changes, flag):
    with pytest.raises(ConfigError, match=flag):
        Config(**changes).validate()


def test_grid_box_defaults_and_spelling():
    assert Config().grid_bounds == ((-1.5,) * 3, (1.5,) * 3)
    # NDC: the depth range [-1, 1], and room beside the reference camera's frustum.
    assert Config(dataset="llff").grid_bounds == ((-1.5, -1.5, -1.0), (1.5, 1.5, 1.0))
    assert Config(dataset="llff", spherify=True).grid_bounds == ((-1.0,) * 3, (1.0,) * 3)
    assert Config(grid_box="2").grid_bounds == ((-2.0,) * 3, (2.0,) * 3)
    assert Config(grid_box="-1,-2,-3,1,2,3").grid_bounds == ((-1, -2, -3), (1, 2, 3))


def test_rays_leaving_the_box_are_counted_and_warned_about():
    origins = np.asarray([[0.0, 0.0, -1.0], [0.5, 0.0, -1.0], [0.9, 0.0, -1.0], [2.0, 0, -1]])
    # Towards +z; the third drifts out through x = 1 before t = 1, the fourth starts out.
    directions = np.asarray([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0], [0.3, 0.0, 2.0], [0, 0, 2.0]])
    cube = ((-1.0,) * 3, (1.0,) * 3)
    assert grid_lib.fraction_leaving_box(origins, directions, 0.0, 1.0, cube) == 0.5
    assert grid_lib.fraction_leaving_box(origins, directions, 0.0, 0.25, cube) == 0.25
    (warning,) = grid_lib.ndc_box_warnings(cube, origins, directions, 0.0, 1.0)
    assert warning.startswith("50.0% of the training rays leave") and "--grid_box" in warning
    wide = ((-2.5, -1.0, -1.0), (2.5, 1.0, 1.0))
    assert grid_lib.ndc_box_warnings(wide, origins, directions, 0.0, 1.0) == []


@pytest.mark.slow
def test_culling_drops_only_steps_behind_opaque_matter():
    config = _config(cull_samples_per_ray=64)
    rays = _rays(40, seed=2)
    occupied = jnp.ones((4**3,), bool)
    theta = _theta()
    field = _analytic_field(theta, rays, density_scale=10.0)

    def density(ray_index, t):
        return field(ray_index, t)[1]

    def run(cfg):
        return ray_marching.train_pass(field, rays, occupied, cfg, NO_DRAWS, density_field=density)

    whole = jax.jit(lambda: run(dataclasses.replace(config, cull_samples_per_ray=0)))()
    culled = jax.jit(lambda: run(config))()
    assert bool(jnp.all(culled.fits))
    stop = ray_marching.EARLY_STOP_TRANSMITTANCE
    np.testing.assert_allclose(culled.rgb, whole.rgb, atol=2 * stop)
    np.testing.assert_allclose(culled.acc, whole.acc, atol=2 * stop)
    opaque = np.asarray(whole.acc) > 1 - stop
    assert opaque.any()
    assert np.all(np.asarray(culled.num_samples)[opaque] < np.asarray(whole.num_samples)[opaque])
    np.testing.assert_array_equal(
        np.asarray(culled.num_samples)[~opaque], np.asarray(whole.num_samples)[~opaque]
    )
    # A culling budget too small for a ray leaves it out of the loss.
    small = jax.jit(lambda: run(dataclasses.replace(config, cull_samples_per_ray=2)))()
    assert not bool(jnp.all(small.fits))


def test_a_sweep_can_sweep_the_sampler():
    from jaxnerf.sweep.axes import parse_grid

    (axis,) = parse_grid(["sampler=hierarchical,occupancy"])
    assert [p.overrides for p in axis.points] == [
        (("sampler", "hierarchical"),),
        (("sampler", "occupancy"),),
    ]


def _looking_at_origin(centres):
    """[N, 4, 4] OpenGL poses at the centres, each looking at the origin."""
    poses = []
    for centre in np.asarray(centres, float):
        back = centre / np.linalg.norm(centre)
        right = np.cross([0.0, 0.0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, up, back], axis=-1)
        pose[:3, 3] = centre
        poses.append(pose)
    return np.stack(poses)


def test_box_warnings_name_cameras_inside_and_a_box_nobody_sees():
    ring = _looking_at_origin([[4, 0, 1], [0, 4, 1], [-4, 0, 1], [0, -4, 1]])
    box = ((-1.5,) * 3, (1.5,) * 3)
    assert grid_lib.box_warnings(box, ring) == []
    (inside,) = grid_lib.box_warnings(((-5.0,) * 3, (5.0,) * 3), ring)
    assert "4 of 4 cameras are inside" in inside and "--grid_box" in inside
    (elsewhere,) = grid_lib.box_warnings(((10.0,) * 3, (11.0,) * 3), ring)
    assert "no camera looks at" in elsewhere


def test_check_reports_the_grid_box(tmp_path):
    from jaxnerf import check
    from jaxnerf.scenes import builtin

    root = builtin.write_builtin_scene(
        tmp_path / "s", image_size=8, num_train=2, num_val=1, num_test=1
    )
    config = Config(data_dir=str(root), sampler="occupancy").validate()
    summary = check.check_scene(config)
    assert "occupancy grid: 128^3 cells over [-1.5, -1.5, -1.5] to [1.5, 1.5, 1.5]" in summary
    assert "warning" not in summary
    inside = check.check_scene(dataclasses.replace(config, grid_box="10"))
    assert "cameras are inside the occupancy grid's box" in inside


def test_step_variants_change_only_the_named_fields_with_their_types():
    from experiments import step_variants

    base = Config(sampler="occupancy")
    variant = step_variants.variant_config(
        base, "grid_update_cells=65536,grid_decay=0.5,random_background=true"
    )
    assert variant.grid_update_cells == 65536 and isinstance(variant.grid_update_cells, int)
    assert variant.grid_decay == 0.5 and variant.random_background is True
    restored = dataclasses.replace(
        variant,
        grid_update_cells=base.grid_update_cells,
        grid_decay=base.grid_decay,
        random_background=base.random_background,
    )
    assert restored == base
    with pytest.raises(ConfigError, match="grid_cells"):
        step_variants.variant_config(base, "grid_cells=3")


@pytest.mark.slow
def test_packed_distances_are_the_march_steps_they_name():
    config = _config()
    rays = _rays(16, seed=5)
    occupied = jnp.ones((4**3,), bool)
    for jitter in (None, jax.random.uniform(jax.random.key(7), (16,))):
        marched = march(rays, occupied, config, jitter)
        pack = sampling.pack_samples(marched.keep, 16 * 40)
        got = ray_marching.packed_distances(marched, pack.ray_index, pack.step_index)
        every = _step_distances(marched)
        rows = np.minimum(np.asarray(pack.ray_index), 15)
        want = np.asarray(every)[rows, np.asarray(pack.step_index)]
        used = np.asarray(pack.valid)
        assert used.sum() > 100
        np.testing.assert_allclose(np.asarray(got)[used], want[used], rtol=1e-6)


@pytest.mark.slow
def test_march_keeps_the_steps_inside_the_box_interval_and_occupied_cells():
    # The march counts each ray's steps inside [t_start, t_end) once; here every step
    # is tested on its own in float64: in the box, before far and past near, in an
    # occupied cell of a random grid. Rays start inside the box too (near = 0.5 there).
    config = _config(grid_resolution=8, march_steps=60, near=0.5, far=3.5)
    rng = np.random.default_rng(11)
    occupied = jnp.asarray(rng.uniform(size=8**3) < 0.4)
    rays = _rays(300, seed=4)
    inner = Rays(
        jnp.asarray(rng.uniform(-0.5, 0.5, (60, 3)), jnp.float32), rays.directions[:60],
        rays.viewdirs[:60],
    )  # fmt: skip
    rays = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), rays, inner)
    jitter = jax.random.uniform(jax.random.key(2), (360,))
    for offsets in (None, jitter):
        marched = march(rays, occupied, config, offsets)
        t = np.asarray(_step_distances(marched), np.float64)
        origins = np.asarray(rays.origins, np.float64)
        points = origins[:, None, :] + t[..., None] * np.asarray(rays.directions)[:, None, :]
        in_box = np.all(np.abs(points) <= 1.0, axis=-1)
        cells = np.clip(np.floor((points + 1.0) / 2.0 * 8), 0, 7).astype(int)
        flat = (cells[..., 0] * 8 + cells[..., 1]) * 8 + cells[..., 2]
        in_range = (t >= config.near) & (t < config.far)
        want = in_box & in_range & np.asarray(occupied)[flat]
        got = np.asarray(marched.keep)
        assert want.sum() > 2000 and want.shape == got.shape
        # Float32 against float64 may differ only at a face of the box or a cell.
        assert (got != want).sum() <= 3, (got != want).sum()
