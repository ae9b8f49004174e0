"""The optimized train step and renderer against the plain NeRF of jaxnerf/nerf/reference.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.nerf import grouping, model, rays, reference
from jaxnerf.nerf.samplers import hierarchical
from jaxnerf.nerf.samplers.base import group_size
from jaxnerf.nerf.samplers.registry import sampler_for
from jaxnerf.training import train_step


@pytest.fixture(scope="module")
def config(tiny_config):
    # Fine samples, density noise, a skip connection and two direction layers: every
    # branch of the fast path that has a plain counterpart.
    return dataclasses.replace(
        tiny_config,
        batch_size=24,
        net_depth=3,
        skip_layer=1,
        net_depth_viewdirs=2,
        density_noise=0.5,
        group_rays=0,
    )


def _rays(n, seed=0):
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(n, 3)).astype(np.float32) * 0.3 + [0, 0, 4]
    directions = rng.normal(size=(n, 3)).astype(np.float32) * 0.2 + [0, 0, -1]
    return rays.Rays(
        jnp.asarray(origins), jnp.asarray(directions), rays.unit_vectors(jnp.asarray(directions))
    )


@pytest.fixture(scope="module")
def trained_params(config):
    """Parameters a few steps into training, so that the density is not near zero."""
    state = train_step.init_state(config)
    all_rays = _rays(256, seed=1)
    pixels = jnp.asarray(np.random.default_rng(2).random((256, 3)), jnp.float32)
    for _ in range(3):
        state, _ = train_step.train_step(state, all_rays, pixels, config.for_compile())
    return state.params


# The plain NeRF compiled (op by op it is slow), like the fast path it is compared with.
plain_render = jax.jit(reference.render, static_argnames="config")
plain_step = jax.jit(reference.train_step, static_argnames="config")
fast_render = jax.jit(hierarchical.render_rays, static_argnames="config")


@pytest.mark.slow
def test_randomized_pass_matches_the_plain_nerf(config, trained_params):
    params = trained_params
    batch = _rays(24)
    noise = hierarchical.draw_noise(jax.random.key(3), 24, config)
    fast = fast_render(params, batch, config, noise)
    plain = plain_render(params, batch, config, noise)
    for result, (color, depth, acc, weights) in zip(fast, plain, strict=True):
        np.testing.assert_allclose(result.rgb, color, atol=2e-5)
        np.testing.assert_allclose(result.acc, acc, atol=2e-5)
        np.testing.assert_allclose(result.weights, weights, atol=2e-5)
        np.testing.assert_allclose(result.depth, depth, rtol=1e-4)
    assert float(jnp.max(plain[-1][2])) > 0.05  # Something is there to render.


@pytest.mark.slow
@pytest.mark.parametrize("group_rays", [0, 4])
def test_grouped_and_chunked_render_matches_the_plain_nerf(config, trained_params, group_rays):
    cfg = dataclasses.replace(config, group_rays=group_rays)
    params = trained_params
    batch = _rays(50)  # Neither the chunk nor the group divides it.
    image = model.render_image(model.TrainedModel(params), batch, cfg, chunk=24)
    color, depth, acc, _ = plain_render(params, batch, cfg)[-1]
    np.testing.assert_allclose(image["rgb"], color, atol=2e-5)
    np.testing.assert_allclose(image["acc"], acc, atol=2e-5)
    np.testing.assert_allclose(image["depth"], depth, rtol=1e-4)


@pytest.mark.slow
def test_train_step_matches_the_plain_step(config):
    cfg = dataclasses.replace(config, group_rays=6).for_compile()  # Four groups per batch.
    all_rays = _rays(200, seed=4)
    all_pixels = jnp.asarray(np.random.default_rng(5).random((200, 3)), jnp.float32)
    fast = plain = train_step.init_state(cfg)
    for _ in range(3):
        # The batch and draws of step k, as train_step makes them from (seed, k).
        batch_key, render_key = jax.random.split(train_step.step_key(cfg, plain.step))
        index = jax.random.randint(batch_key, (cfg.batch_size,), 0, 200)
        noise = hierarchical.draw_noise(render_key, cfg.batch_size, cfg)
        batch = rays.Rays(*(x[index] for x in all_rays))
        plain, plain_loss = plain_step(plain, batch, all_pixels[index], noise, cfg)
        fast, stats = train_step.train_step(fast, all_rays, all_pixels, cfg)
        np.testing.assert_allclose(stats["loss"], plain_loss, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(fast.params), jax.tree.leaves(plain.params), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.slow
def test_grouping_changes_only_the_order_of_sums(config):
    batch = _rays(24)
    pixels = jnp.asarray(np.random.default_rng(6).random((24, 3)), jnp.float32)
    params = train_step.init_state(config).params
    outputs = []
    loss_and_grads = jax.jit(train_step.loss_and_grads, static_argnames=("config", "mesh"))
    for group_rays in (24, 3):
        cfg = dataclasses.replace(config, group_rays=group_rays)
        assert group_size(sampler_for(cfg), 24, cfg) == group_rays
        loss, stats, grads = loss_and_grads(params, None, jax.random.key(7), batch, pixels, cfg)
        outputs.append((loss, stats, grads))
    for loss, stats, grads in outputs[1:]:
        np.testing.assert_allclose(loss, outputs[0][0], rtol=1e-6)
        for name in ("mse", "mse_coarse", "acc", "acc_min", "acc_max"):
            np.testing.assert_allclose(stats[name], outputs[0][1][name], rtol=1e-5, atol=1e-7)
        for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(outputs[0][2]), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7)


def test_group_size_divides_the_batch_and_splits_over_devices(config):
    cpu_auto = dataclasses.replace(config, num_coarse_samples=64, num_fine_samples=128)
    expected = grouping.CPU_SAMPLES_PER_GROUP // 192
    assert group_size(sampler_for(cpu_auto), 1024, cpu_auto) == expected
    # The largest multiple of the device count that divides the batch and is at most
    # the target (worked out by hand), so groups really are smaller than the batch.
    cases = [(24, 5, 1, 4), (1000, 64, 8, 40), (96, 1, 4, 4), (7, 3, 1, 1), (48, 48, 2, 48)]
    for batch, target, num_devices, expected in cases:
        cfg = dataclasses.replace(config, group_rays=target)
        got = group_size(sampler_for(cfg), batch, cfg, num_devices)
        assert got == expected, (batch, target, num_devices)


@pytest.mark.slow
def test_mixed_precision_stays_close_and_keeps_float32_state(config, trained_params):
    params = trained_params
    batch = _rays(24)
    bf16 = dataclasses.replace(config, mixed_precision=True)
    exact = fast_render(params, batch, config)[-1]
    mixed = fast_render(params, batch, bf16)[-1]
    assert mixed.rgb.dtype == jnp.float32 and mixed.weights.dtype == jnp.float32
    # bfloat16 keeps 8 bits of mantissa: colours agree to about 1%, not to 1e-6.
    np.testing.assert_allclose(mixed.rgb, exact.rgb, atol=3e-2)
    assert float(jnp.max(jnp.abs(mixed.rgb - exact.rgb))) > 1e-6  # It did change precision.
    state = train_step.init_state(bf16)
    state, stats = train_step.train_step(
        state, _rays(64), jnp.zeros((64, 3)), dataclasses.replace(bf16, batch_size=16).for_compile()
    )
    assert bool(stats["finite"])
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(state.params))


def test_auto_chunk_follows_free_memory(config, monkeypatch):
    big = dataclasses.replace(config, group_rays=16)
    monkeypatch.setattr(devices, "free_memory_bytes", lambda device=None: 64 << 30)
    roomy = model.auto_chunk(40000, big)
    monkeypatch.setattr(devices, "free_memory_bytes", lambda device=None: 1 << 20)
    tight = model.auto_chunk(40000, big)
    assert tight < roomy <= grouping.MAX_AUTO_CHUNK
    for chunk in (roomy, tight):
        assert chunk % 16 == 0
        num_chunks = -(-40000 // chunk)
        assert num_chunks * chunk - 40000 < 16 * num_chunks  # Padding below a group per chunk.
    # Without grouping (as on an accelerator) each ray's samples count against memory.
    monkeypatch.setattr(grouping, "group_size", lambda batch, *_: batch)
    whole = model.auto_chunk(40000, big, num_devices=4)
    assert whole % 4 == 0 and whole < tight


@pytest.mark.slow
def test_auto_chunk_renders_the_same_image(config, trained_params):
    params = trained_params
    batch = _rays(30)
    auto = model.render_image(model.TrainedModel(params), batch, config, chunk=0)
    given = model.render_image(model.TrainedModel(params), batch, config, chunk=8)
    np.testing.assert_allclose(auto["rgb"], given["rgb"], atol=1e-6)


@pytest.mark.parametrize(
    "fields",
    [
        dict(lr_init=2e-3, lr_final=1e-4, max_steps=1000, lr_warmup_steps=100),
        dict(lr_schedule="exponential_original", lr_init=5e-4, lr_decay_steps=500000),
    ],
)
def test_the_plain_schedule_agrees_with_the_train_steps(fields):
    cfg = Config(**fields)
    steps = jnp.array([0, 1, 50, 100, 999, 1000, 5000])
    np.testing.assert_allclose(
        reference.learning_rate(steps, cfg), train_step.learning_rate(steps, cfg), rtol=1e-5
    )
