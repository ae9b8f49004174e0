import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxnerf.config import Config
from jaxnerf.nerf import encoding, model, networks, rays, reference
from jaxnerf.nerf.samplers import hierarchical
from jaxnerf.nerf.samplers import registry as samplers

# Compiled as one program: op by op, the forward pass compiles dozens of tiny ones.
render_rays = jax.jit(hierarchical.render_rays, static_argnames="config")


def _random_rays(n, seed=0):
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(n, 3)).astype(np.float32) * 0.1 + [0, 0, 4]
    directions = rng.normal(size=(n, 3)).astype(np.float32) * 0.3 + [0, 0, -1]
    return rays.Rays(origins, directions, np.asarray(rays.unit_vectors(directions)))


@pytest.mark.slow
def test_chunked_render_equals_unchunked(tiny_config):
    params = samplers.init_params(jax.random.key(0), tiny_config)
    batch = _random_rays(250)  # Not a multiple of the chunk: the last is padded.
    chunked = model.render_image(model.TrainedModel(params), batch, tiny_config, chunk=96)
    whole = render_rays(params, batch, tiny_config)[-1]
    np.testing.assert_allclose(chunked["rgb"], whole.rgb, atol=1e-6)
    np.testing.assert_allclose(chunked["depth"], whole.depth, atol=1e-5)
    np.testing.assert_allclose(chunked["acc"], whole.acc, atol=1e-6)
    image_rays = jax.tree.map(lambda x: x[:240].reshape(12, 20, 3), batch)
    image = model.render_image(model.TrainedModel(params), image_rays, tiny_config, chunk=64)
    assert image["rgb"].shape == (12, 20, 3)
    np.testing.assert_allclose(image["rgb"].reshape(-1, 3), whole.rgb[:240], atol=1e-6)


@pytest.mark.slow
def test_mlp_matches_plain_reference(tiny_config):
    cfg = dataclasses.replace(tiny_config, net_depth=3, skip_layer=1)
    params = samplers.init_params(jax.random.key(1), cfg)["coarse"]
    rng = np.random.default_rng(0)
    points = rng.normal(size=(5, 7, 3)).astype(np.float32)
    dirs = rng.normal(size=(5, 3)).astype(np.float32)
    points_enc = encoding.positional_encoding(points, cfg.num_freqs_xyz)
    dirs_enc = encoding.positional_encoding(dirs, cfg.num_freqs_dir)
    rgb, density = jax.jit(networks.make_mlp(cfg).apply)({"params": params}, points_enc, dirs_enc)
    ref_rgb, ref_density = jax.jit(reference.mlp, static_argnums=3)(
        params, points_enc, dirs_enc, cfg
    )
    np.testing.assert_allclose(rgb, ref_rgb, atol=1e-5)
    np.testing.assert_allclose(density, ref_density, atol=1e-5)
    assert params["trunk_2"]["kernel"].shape[0] == cfg.net_width + points_enc.shape[-1]


def test_without_fine_network_or_viewdirs(tiny_config):
    cfg = dataclasses.replace(tiny_config, num_fine_samples=0, use_viewdirs=False)
    params = samplers.init_params(jax.random.key(0), cfg)
    assert set(params) == {"coarse"} and "feature" not in params["coarse"]
    results = render_rays(
        params, _random_rays(4), cfg, hierarchical.draw_noise(jax.random.key(1), 4, cfg)
    )
    assert len(results) == 1 and results[0].weights.shape == (4, cfg.num_coarse_samples)


def test_paper_network_shape():
    # 8 layers of 256 with the 63-wide input fed again after layer 4 (index 4), a
    # 27-wide direction encoding meeting the 256 feature in a 128 layer.
    params = samplers.init_params(jax.random.key(0), Config())
    assert set(params) == {"coarse", "fine"}
    kernels = {name: layer["kernel"].shape for name, layer in params["fine"].items()}
    assert kernels["trunk_0"] == (63, 256) and kernels["trunk_4"] == (256, 256)
    assert kernels["trunk_5"] == (256 + 63, 256) and "trunk_8" not in kernels
    assert kernels["density"] == (256, 1) and kernels["feature"] == (256, 256)
    assert kernels["viewdirs_0"] == (256, 128) and kernels["viewdirs_0_dir"] == (27, 128)
    assert kernels["rgb"] == (128, 3)


def test_dense_matmul_gradients_equal_autodiff_of_the_plain_product():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2048, 24)), jnp.float32)  # Rows split in blocks.
    kernel = jnp.asarray(rng.normal(size=(24, 16)), jnp.float32)
    weights = jnp.asarray(rng.normal(size=(2048, 16)), jnp.float32)

    def loss(matmul):
        return lambda x, k: jnp.sum(jnp.tanh(matmul(x, k)) * weights)

    plain = jax.jit(jax.grad(loss(jnp.matmul), argnums=(0, 1)))(x, kernel)
    for dtype, tolerance in ((jnp.float32, 1e-4), (jnp.bfloat16, 3e-2)):
        matmul = functools.partial(networks.dense_matmul, compute_dtype=dtype)
        fast = jax.jit(jax.grad(loss(matmul), argnums=(0, 1)))(x, kernel)
        for got, want in zip(fast, plain, strict=True):
            assert got.dtype == jnp.float32
            scale = float(jnp.max(jnp.abs(want)))
            np.testing.assert_allclose(got, want, atol=tolerance * scale)


@pytest.mark.slow
def test_initial_parameters_are_glorot_uniform_like_flax_draws_them():
    # The one-draw initialiser against Flax's own init of the same network: the same
    # tree of shapes and dtypes, biases 0, and every kernel uniform on the Glorot
    # interval (its bounds, mean and variance), each layer and network drawn apart.
    cfg = Config()
    params = samplers.init_params(jax.random.key(0), cfg)
    points = jnp.zeros((1, 1, encoding.encoded_size(3, cfg.num_freqs_xyz, True)))
    dirs = jnp.zeros((1, encoding.encoded_size(3, cfg.num_freqs_dir, True)))
    flax_params = jax.jit(networks.make_mlp(cfg).init)(jax.random.key(0), points, dirs)["params"]
    for name in ("coarse", "fine"):
        assert jax.tree.structure(params[name]) == jax.tree.structure(flax_params)
        for ours, theirs in zip(
            jax.tree.leaves(params[name]), jax.tree.leaves(flax_params), strict=True
        ):
            assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
    first_values = set()
    for layer in params["fine"].values():
        assert "bias" not in layer or not np.any(layer["bias"])
        kernel = np.asarray(layer["kernel"], np.float64)
        limit = np.sqrt(6.0 / sum(kernel.shape))
        assert np.abs(kernel).max() <= limit
        if kernel.size >= 8192:
            # n uniform draws: the mean within 5 standard errors of 0, the variance
            # within 5% of limit^2 / 3, and both ends of the interval reached.
            assert abs(kernel.mean()) < 5 * limit / np.sqrt(3 * kernel.size)
            assert abs(kernel.var() / (limit**2 / 3) - 1) < 0.05
            assert np.abs(kernel).max() > 0.99 * limit
        first_values.add(float(kernel.flat[0] / limit))
    assert len(first_values) == len(params["fine"])  # No layer repeats another's draw.
    coarse, fine = (np.asarray(params[n]["trunk_1"]["kernel"]) for n in ("coarse", "fine"))
    assert abs(np.corrcoef(coarse.ravel(), fine.ravel())[0, 1]) < 0.02
