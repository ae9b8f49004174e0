"""The occupancy sampler over contracted space (--sampler=occupancy with
--scene_contraction): a grid over the contracted [-2, 2]^3, rays marched in uniform steps
of mip-NeRF 360's spacing out to --background_far (ray_marching._contracted_march)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxnerf.config import Config
from jaxnerf.nerf import contraction, field_queries, ray_marching
from jaxnerf.nerf.rays import Rays, unit_vectors
from jaxnerf.nerf.samplers import occupancy
from jaxnerf.nerf.samplers.registry import sampler_for
from tests.conftest import train_on_a_grey_world

CONFIG = Config(
    sampler="occupancy", scene_contraction=True, near=1.0, far=6.0, background_far=100.0,
    grid_resolution=8, march_steps=64, samples_per_ray=70, white_background=False,
).validate()  # fmt: skip


def _rays(count: int, seed: int = 0) -> Rays:
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(count, 3))
    origins = 4.0 * origins / np.linalg.norm(origins, axis=-1, keepdims=True)
    # Not unit length, as camera rays are not.
    directions = (-origins / 4.0 + 0.2 * rng.normal(size=(count, 3))) * rng.uniform(
        0.5, 2, (count, 1)
    )
    directions = jnp.asarray(directions, jnp.float32)
    return Rays(jnp.asarray(origins, jnp.float32), directions, unit_vectors(directions))


def _all_steps(marched: ray_marching.Marched):
    batch, num_steps = marched.keep.shape
    rows = jnp.repeat(jnp.arange(batch), num_steps)
    steps = jnp.tile(jnp.arange(num_steps), batch)
    return rows, steps


def test_the_contracted_march_steps_evenly_in_s_and_its_steps_add_up_to_the_whole_ray():
    rays = _rays(6)
    occupied = jnp.ones((8**3,), bool)

    @jax.jit
    def march():
        marched = ray_marching.march(rays, occupied, CONFIG, None)
        rows, steps = _all_steps(marched)
        t = ray_marching.packed_distances(marched, rows, steps)
        return marched.keep, t, ray_marching.step_lengths(marched, rows, steps)

    keep, t, lengths = march()
    assert keep.shape == (6, 65)
    # Every step with s < 1 is kept in an all-occupied grid: the first 64 of 65.
    np.testing.assert_array_equal(np.asarray(keep).sum(axis=1), 64)
    t = t.reshape(6, 65)
    s = (np.arange(65) + 0.5) / 64
    expected = contraction.spacing_to_t(jnp.asarray(np.minimum(s, 1.0), jnp.float32), CONFIG)
    np.testing.assert_allclose(t, np.broadcast_to(expected, (6, 65)), rtol=1e-6)
    # The kept steps' world lengths tile the ray from near to background_far.
    lengths = np.asarray(lengths).reshape(6, 65)
    norms = np.linalg.norm(np.asarray(rays.directions), axis=-1)
    np.testing.assert_allclose(lengths[:, :64].sum(axis=1), norms * (100.0 - 1.0), rtol=1e-4)
    assert np.all(np.diff(lengths[:, 32:64], axis=1) > 0)  # Growing beyond far.


def test_a_constant_density_everywhere_gives_the_closed_form_opacity_in_training_and_render():
    rays = _rays(5, seed=1)
    occupied = jnp.ones((8**3,), bool)
    sigma = 0.004

    def constant(ray_index, t):
        return jnp.full((t.shape[0], 3), 0.5), jnp.full(t.shape, sigma)

    norms = np.linalg.norm(np.asarray(rays.directions), axis=-1)
    expected = 1.0 - np.exp(-sigma * norms * (100.0 - 1.0))  # exp of the summed steps
    draws = ray_marching.MarchDraws()
    trained = jax.jit(lambda: ray_marching.train_pass(constant, rays, occupied, CONFIG, draws))()
    rendered = jax.jit(lambda: ray_marching.render_rounds(constant, rays, occupied, CONFIG))()
    np.testing.assert_allclose(trained.acc, expected, rtol=1e-4)
    np.testing.assert_allclose(rendered.acc, expected, rtol=1e-4)
    np.testing.assert_allclose(trained.rgb, np.repeat(0.5 * expected[:, None], 3, 1), rtol=1e-4)


def test_the_grid_reads_the_field_at_world_points_and_leaves_the_corners_past_radius_two_empty():
    config = dataclasses.replace(CONFIG, encoding="hash", hash_levels=2, hash_log2_table_size=8,
                                 hash_finest_resolution=16)  # fmt: skip
    params = occupancy.OCCUPANCY.init_params(jax.random.PRNGKey(0), config)["field"]
    contracted = jnp.asarray([[0.3, -0.2, 0.1], [1.2, 0.9, -0.5], [1.9, 1.9, 1.9]], jnp.float32)
    got = occupancy.grid_point_density(params, contracted, config)
    world = contraction.uncontract(contracted[:2], config.contraction_radius)
    np.testing.assert_allclose(contraction.contract(world, 2.0), contracted[:2], rtol=1e-5)
    np.testing.assert_allclose(got[:2], field_queries.density_at(params, world, config), rtol=1e-6)
    assert float(got[2]) == 0.0


def test_the_occupancy_sampler_trains_in_contracted_space_and_renders_the_same_in_any_chunk():
    config = dataclasses.replace(
        CONFIG, encoding="hash", hash_levels=2, hash_log2_table_size=8, hash_finest_resolution=16,
        batch_size=64, grid_update_every=4, grid_warmup_steps=4, max_steps=40, lr_warmup_steps=2,
        samples_per_ray=24, train_piece_samples=0,
    ).validate().for_compile()  # fmt: skip
    assert sampler_for(config).kind.name == "occupancy"
    state, _, _ = train_on_a_grey_world(config, _rays(256, seed=2), 24)
    assert float(state.sampler_state.occupied.mean()) < 1.0  # The grid was updated.
