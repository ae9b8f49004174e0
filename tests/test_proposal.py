"""The proposal sampler and scene contraction against closed forms and brute force."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.nerf import contraction, model
from jaxnerf.nerf.rays import Rays, unit_vectors
from jaxnerf.nerf.samplers import base, proposal
from jaxnerf.nerf.samplers.base import Group
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.training import train_step
from tests.conftest import step_statistic_names, train_on_a_grey_world

TINY = Config(
    sampler="proposal", encoding="hash", batch_size=64, proposal_samples=12, final_samples=6,
    hash_levels=2, hash_log2_table_size=8, hash_finest_resolution=32, scene_contraction=True,
    background_far=50.0, max_steps=40, lr_warmup_steps=2, group_rays=32,
).validate().for_compile()  # fmt: skip


def _rays(count: int, seed: int = 0) -> Rays:
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(count, 3))
    origins = jnp.asarray(4.0 * origins / np.linalg.norm(origins, axis=-1, keepdims=True))
    directions = jnp.asarray(-origins / 4.0 + 0.2 * rng.normal(size=(count, 3)), jnp.float32)
    return Rays(origins.astype(jnp.float32), directions, unit_vectors(directions))


def test_contraction_keeps_the_ball_and_squeezes_the_rest_below_radius_two():
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    distances = np.exp(rng.uniform(np.log(0.01), np.log(1e6), size=(200, 1)))
    points = directions * distances
    out = np.asarray(contraction.contract(jnp.asarray(points, jnp.float32), 3.0))
    norms = np.linalg.norm(out, axis=-1)
    x = distances[:, 0] / 3.0
    want = np.where(x <= 1, x, 2 - 1 / np.maximum(x, 1))
    np.testing.assert_allclose(norms, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out / norms[:, None], directions, atol=1e-5)  # Same direction.
    assert norms.max() < contraction.CONTRACTED_RADIUS


def test_the_spacing_covers_near_to_far_linearly_then_disparity_to_the_background():
    cfg = dataclasses.replace(TINY, near=1.0, far=6.0, background_far=1000.0)
    s = jnp.linspace(0.0, 1.0, 101)
    t = np.asarray(contraction.spacing_to_t(s, cfg))
    assert t[0] == pytest.approx(1.0) and t[50] == pytest.approx(6.0)
    assert t[-1] == pytest.approx(1000.0, rel=1e-4) and np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t[:51], 1.0 + 10.0 * np.asarray(s[:51]), rtol=1e-6)
    u = 2 * np.asarray(s[50:]) - 1  # Linear in disparity beyond far.
    np.testing.assert_allclose(1 / t[50:], (1 - u) / 6.0 + u / 1000.0, rtol=1e-5)
    bounded = dataclasses.replace(cfg, background_far=0.0)
    np.testing.assert_allclose(contraction.spacing_to_t(s, bounded), 1.0 + 5.0 * s, rtol=1e-6)


def test_interval_weights_of_a_constant_slab_match_the_closed_form():
    # Density 0.7 between t = 2 and 3 and nothing elsewhere, rays of length 2: the light
    # absorbed is 1 - exp(-0.7 * 1 * 2), and it is absorbed in the slab alone.
    edges = jnp.asarray([np.linspace(0.0, 5.0, 51)], jnp.float32)
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    density = jnp.where((mids > 2) & (mids < 3), 0.7, 0.0)
    rays = Rays(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, 2.0]]), jnp.asarray([[0.0, 0.0, 1.0]]))
    weights = proposal.interval_weights(density, edges, rays)
    assert float(jnp.sum(weights)) == pytest.approx(1 - np.exp(-1.4), rel=1e-5)
    assert float(jnp.sum(jnp.where(density > 0, 0.0, weights))) == 0.0


def _brute_interlevel(s, w, ps, pw):
    total = 0.0
    for i in range(len(w)):
        overlap = [j for j in range(len(pw)) if ps[j] < s[i + 1] and ps[j + 1] > s[i]]
        bound = sum(pw[j] for j in overlap)
        total += max(0.0, w[i] - bound) ** 2 / (w[i] + 1e-7)
    return total


def test_interlevel_loss_is_the_overlap_bound_of_brute_force():
    rng = np.random.default_rng(1)
    for _ in range(5):
        s = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(size=7)]))
        ps = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(size=5)]))
        w, pw = rng.dirichlet(np.ones(8)) * 0.9, rng.dirichlet(np.ones(6)) * 0.8
        got = proposal.interlevel_loss(*(jnp.asarray(a[None], jnp.float32) for a in (s, w, ps, pw)))
        assert float(got[0]) == pytest.approx(_brute_interlevel(s, w, ps, pw), rel=1e-4, abs=1e-7)
    # A proposal equal to the final histogram bounds it everywhere: no loss.
    same = proposal.interlevel_loss(*(jnp.asarray(a[None], jnp.float32) for a in (s, w, s, w)))
    assert float(same[0]) == pytest.approx(0.0, abs=1e-6)


def test_distortion_loss_is_the_double_sum_of_its_definition():
    rng = np.random.default_rng(2)
    s = np.sort(np.concatenate([[0.0, 1.0], rng.uniform(size=9)]))
    w = rng.dirichlet(np.ones(10)) * 0.95
    mids, widths = 0.5 * (s[1:] + s[:-1]), np.diff(s)
    want = np.sum(w[:, None] * w[None, :] * np.abs(mids[:, None] - mids[None, :]))
    want += np.sum(w**2 * widths) / 3
    got = proposal.distortion_loss(
        jnp.asarray(s[None], jnp.float32), jnp.asarray(w[None], jnp.float32)
    )
    assert float(got[0]) == pytest.approx(want, rel=1e-5)


def test_the_proposal_sampler_trains_and_renders_the_same_in_any_chunk():
    assert set(train_step.init_state(TINY).params) == {"field", "proposal_0"}
    state, stats, whole = train_on_a_grey_world(TINY, _rays(512), 30)
    assert state.sampler_state is None
    assert 0.0 <= float(stats["interlevel_loss"]) < 0.1
    assert set(stats) == step_statistic_names(TINY)
    evaluations = sampler_for(TINY).evaluations_per_ray(whole, TINY)
    assert np.all(evaluations == 12 + 6)


def test_renders_run_in_groups_of_eight_times_the_training_samples_with_the_same_pixels():
    auto = dataclasses.replace(TINY, group_rays=0)
    sampler = sampler_for(auto)
    assert sampler.sizing_samples_per_ray(auto) == 18
    # The same 4096 rays: training groups of the largest divisor <= 12288 // 18 = 682,
    # render groups of the largest <= 8 * 12288 // 18 = 5461.
    assert base.group_size(sampler, 4096, auto) == 512
    assert base.render_group_size(sampler, 4096, auto) == 4096
    # Parameters far from their initial zeros, so that every ray has colour and density.
    state = train_step.init_state(auto)
    leaves, tree = jax.tree.flatten(state.params)
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    params = jax.tree.unflatten(
        tree, [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    )
    trained = model.TrainedModel(params)
    view = _rays(4096, seed=5)
    render_grouped = model.render_image(trained, view, auto, 4096)  # One group.
    in_512s = dataclasses.replace(auto, group_rays=512)
    train_grouped = model.render_image(trained, view, in_512s, 4096)
    assert float(np.std(render_grouped["rgb"])) > 0.05 and float(render_grouped["acc"].mean()) > 0.5
    for name in ("rgb", "depth", "acc"):
        # Equal up to float rounding, which the resampling turns into a larger change at
        # the odd ray whose sample crosses from one interval into the next.
        differ = ~np.isclose(render_grouped[name], train_grouped[name], rtol=1e-4, atol=1e-5)
        assert differ.mean() < 0.005, (name, differ.mean())
        np.testing.assert_allclose(render_grouped[name], train_grouped[name], rtol=0.05, atol=0.05)


def test_a_random_background_shows_through_an_empty_field_and_not_through_opaque_pixels():
    # An empty field (every parameter 0: no density) renders each ray's background
    # colour itself, on black and on white alike: a transparent pixel costs nothing and an
    # opaque one of colour c costs |background - c|^2.
    sampler = sampler_for(TINY)
    rays = _rays(32)
    colour = np.full((32, 3), 0.3, np.float32)
    alpha = np.zeros((32, 1), np.float32)
    alpha[16:] = 1.0
    pixels = jnp.asarray(np.concatenate([colour * alpha, alpha], -1))
    key = jax.random.PRNGKey(3)
    shapes = jax.eval_shape(lambda: sampler.init_params(key, TINY))
    params = jax.tree.map(lambda leaf: jnp.zeros(leaf.shape, leaf.dtype), shapes)
    loss = jax.jit(sampler.group_loss, static_argnames=("config", "batch"))
    for white in (False, True):
        config = dataclasses.replace(TINY, random_background=True, white_background=white)
        draws = sampler.draws(key, 32, 1, config, jnp.asarray(0))
        per_ray = draws.per_ray
        background = np.asarray(per_ray.background)
        group = Group(rays, pixels, per_ray, draws.per_group)
        _, sums = loss(params, None, group, config=config, batch=32)
        expected = np.sum((background[16:] - colour[16:]) ** 2)
        np.testing.assert_allclose(float(sums["squared_error"]), expected, rtol=1e-5)
    # The samples' draws are those of a run without the background.
    plain, _ = sampler.draws(key, 32, 1, TINY, jnp.asarray(0))
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(per_ray.uniforms), strict=True):
        np.testing.assert_array_equal(a, b)


def test_annealing_starts_from_a_uniform_histogram_and_ends_at_the_proposals_own():
    config = dataclasses.replace(TINY, proposal_anneal_steps=100)
    exponents = [float(proposal.anneal_exponent(jnp.asarray(k), config)) for k in (0, 50, 100, 400)]
    np.testing.assert_allclose(exponents, [0.0, 10 * 0.5 / (9 * 0.5 + 1), 1.0, 1.0], rtol=1e-6)
    # At exponent 0 the final samples are those of a uniform histogram, whatever the
    # proposal network says: two networks give the same samples. At 1 they differ.
    rays = _rays(16)
    sampler = sampler_for(config)
    first = sampler.init_params(jax.random.PRNGKey(0), config)
    second = sampler.init_params(jax.random.PRNGKey(1), config)
    draws = proposal._uniforms(jax.random.PRNGKey(2), 16, config)
    run = jax.jit(lambda p, a: proposal.forward(p, rays, config, draws, a)[1]["s_edges"])
    np.testing.assert_array_equal(run(first, jnp.asarray(0.0)), run(second, jnp.asarray(0.0)))
    assert not np.allclose(run(first, jnp.asarray(1.0)), run(second, jnp.asarray(1.0)))
    per_ray, anneal = sampler.draws(jax.random.PRNGKey(2), 16, 2, config, jnp.asarray(50))
    np.testing.assert_allclose(anneal, [exponents[1]] * 2, rtol=1e-6)


def test_contraction_is_refused_with_the_hierarchical_sampler():
    with pytest.raises(ConfigError, match="--scene_contraction needs --sampler=occupancy or"):
        Config(scene_contraction=True).validate()
    with pytest.raises(ConfigError, match="--background_far"):
        Config(sampler="proposal", background_far=3.0).validate()
