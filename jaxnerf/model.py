"""The NeRF MLP (Flax) and the coarse-to-fine forward pass over a batch of rays."""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from jaxnerf import encoding, parallel, rendering, sampling
from jaxnerf.config import Config
from jaxnerf.rays import Rays

Params = Any

# The paper's TF code used Glorot-uniform initialisation (TF's Dense default).
_dense = functools.partial(nn.Dense, kernel_init=nn.initializers.glorot_uniform())


class NerfMLP(nn.Module):
    """Maps encoded points (and view directions) to raw colour and density.

    The paper's shape by default: net_depth ReLU layers of net_width with the input
    fed in again after layer skip_layer; a density head; then a net_width feature
    layer that meets the view direction in net_depth_viewdirs layers of
    net_width_viewdirs before the RGB head.
    """

    net_depth: int = 8
    net_width: int = 256
    skip_layer: int = 4
    net_depth_viewdirs: int = 1
    net_width_viewdirs: int = 128
    use_viewdirs: bool = True

    @nn.compact
    def __call__(
        self, points_enc: jnp.ndarray, viewdirs_enc: jnp.ndarray | None
    ) -> tuple[jnp.ndarray, jnp.ndarray]:
        """Evaluates the field at every sample of a batch of rays.

        points_enc: [batch, num_samples, dx] float32, encoded sample positions.
        viewdirs_enc: [batch, dd] float32, encoded unit view direction per ray, or
          None when use_viewdirs is off.
        Returns: raw_rgb [batch, num_samples, 3] and raw_density
          [batch, num_samples], both before their activations.
        """
        batch, num_samples, _ = points_enc.shape
        inputs = points_enc.reshape(batch * num_samples, -1)
        x = inputs
        for i in range(self.net_depth):
            x = nn.relu(_dense(self.net_width, name=f"trunk_{i}")(x))
            if i == self.skip_layer and i < self.net_depth - 1:
                x = jnp.concatenate([inputs, x], axis=-1)
        raw_density = _dense(1, name="density")(x)[..., 0]
        if self.use_viewdirs:
            feature = _dense(self.net_width, name="feature")(x)
            # Dense(concat([feature, dir])) split into two matmuls: the direction
            # half is computed once per ray, not once per sample, then broadcast.
            x = _dense(self.net_width_viewdirs, name="viewdirs_0")(feature)
            dir_term = _dense(self.net_width_viewdirs, use_bias=False, name="viewdirs_0_dir")(
                viewdirs_enc
            )
            x = x.reshape(batch, num_samples, -1) + dir_term[:, None, :]
            x = nn.relu(x).reshape(batch * num_samples, -1)
            for i in range(1, self.net_depth_viewdirs):
                x = nn.relu(_dense(self.net_width_viewdirs, name=f"viewdirs_{i}")(x))
        raw_rgb = _dense(3, name="rgb")(x)
        return raw_rgb.reshape(batch, num_samples, 3), raw_density.reshape(batch, num_samples)


def make_mlp(config: Config) -> NerfMLP:
    return NerfMLP(
        net_depth=config.net_depth,
        net_width=config.net_width,
        skip_layer=config.skip_layer,
        net_depth_viewdirs=config.net_depth_viewdirs,
        net_width_viewdirs=config.net_width_viewdirs,
        use_viewdirs=config.use_viewdirs,
    )


def init_params(key: jax.Array, config: Config) -> Params:
    """Parameters of the coarse (and, with fine samples, the fine) network.

    Returns: {"coarse": ..., "fine": ...} (no "fine" when num_fine_samples is 0).
    """
    mlp = make_mlp(config)
    points = jnp.zeros((1, 1, encoding.encoded_size(3, config.num_freqs_xyz, config.include_input)))
    dirs = jnp.zeros((1, encoding.encoded_size(3, config.num_freqs_dir, config.include_input)))
    coarse_key, fine_key = jax.random.split(key)
    params = {"coarse": mlp.init(coarse_key, points, dirs)["params"]}
    if config.num_fine_samples > 0:
        params["fine"] = mlp.init(fine_key, points, dirs)["params"]
    return params


def _evaluate_field(
    key: jax.Array | None,
    mlp: NerfMLP,
    params: Params,
    rays: Rays,
    t_vals: jnp.ndarray,
    config: Config,
    randomized: bool,
) -> rendering.RenderResult:
    points = rays.origins[:, None, :] + t_vals[..., None] * rays.directions[:, None, :]
    points_enc = encoding.positional_encoding(points, config.num_freqs_xyz, config.include_input)
    viewdirs_enc = None
    if config.use_viewdirs:
        viewdirs_enc = encoding.positional_encoding(
            rays.viewdirs, config.num_freqs_dir, config.include_input
        )
    raw_rgb, raw_density = mlp.apply({"params": params}, points_enc, viewdirs_enc)
    density = rendering.density_from_raw(key, raw_density, config.density_noise, randomized)
    return rendering.volume_render(
        jax.nn.sigmoid(raw_rgb), density, t_vals, rays.directions, config.white_background
    )


def render_rays(
    params: Params, key: jax.Array | None, rays: Rays, config: Config, randomized: bool
) -> list[rendering.RenderResult]:
    """The coarse-to-fine forward pass of NeRF for a batch of rays.

    params: from init_params.
    key: PRNG key for stratified jitter, importance sampling and density noise;
      unused (may be None) when randomized is False.
    rays: Rays with leading shape [batch].
    randomized: training mode (random samples, density noise) or deterministic.
    Returns: [coarse result] or [coarse result, fine result].
    """
    keys = jax.random.split(key, 4) if randomized else [None] * 4
    mlp = make_mlp(config)
    batch = rays.origins.shape[0]
    t_vals = sampling.stratified_samples(
        keys[0], config.near, config.far, config.num_coarse_samples, batch, randomized,
        config.lindisp,
    )  # fmt: skip
    coarse = _evaluate_field(keys[1], mlp, params["coarse"], rays, t_vals, config, randomized)
    if config.num_fine_samples == 0:
        return [coarse]
    fine_t_vals = sampling.fine_samples(
        keys[2], t_vals, coarse.weights, config.num_fine_samples, randomized
    )
    fine = _evaluate_field(keys[3], mlp, params["fine"], rays, fine_t_vals, config, randomized)
    return [coarse, fine]


@functools.partial(jax.jit, static_argnames=("config", "mesh"))
def _render_chunk(
    params: Params, rays: Rays, config: Config, mesh: Mesh | None = None
) -> tuple[jnp.ndarray, ...]:
    result = render_rays(params, None, rays, config, randomized=False)[-1]
    outputs = (result.rgb, result.depth, result.disparity, result.acc)
    if mesh is not None:  # Gathered onto every device, so every process holds the image.
        outputs = parallel.constrain_replicated(outputs, mesh)
    return outputs


def render_image(
    params: Params, rays: Rays, config: Config, chunk: int, mesh: Mesh | None = None
) -> dict[str, np.ndarray]:
    """Renders rays of any leading shape deterministically, chunk rays at a time.

    Every chunk has the same shape (the last is padded), so the renderer compiles
    once per chunk size, whatever the image size or count.

    rays: Rays with leading shape [...] (e.g. [height, width]), the same on every
      process.
    mesh: None: render on the default device. Else each chunk is split along rays
      over the mesh's devices (chunk must divide by their count) and gathered.
    Returns: {"rgb": [..., 3], "depth": [...], "disparity": [...], "acc": [...]}
      numpy float32 arrays of the final (fine, or coarse when there is none) pass.
    """
    shape = rays.origins.shape[:-1]
    flat = jax.tree.map(lambda x: np.asarray(x).reshape(-1, x.shape[-1]), rays)
    num_rays = flat.origins.shape[0]
    padding = (-num_rays) % chunk
    if padding:
        flat = jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], padding, 0)]), flat)
    outputs = []
    compile_config = config.for_compile()
    if mesh is not None:
        parallel.check_divides("chunk", chunk, mesh)
        params = parallel.replicate(params, mesh)
    for start in range(0, num_rays + padding, chunk):
        piece = Rays(*(x[start : start + chunk] for x in flat))
        if mesh is not None:
            piece = parallel.shard_rows(piece, mesh)
        outputs.append(jax.device_get(_render_chunk(params, piece, compile_config, mesh)))
    rgb, depth, disparity, acc = (
        np.concatenate(parts)[:num_rays] for parts in zip(*outputs, strict=True)
    )
    return {
        "rgb": rgb.reshape(*shape, 3),
        "depth": depth.reshape(shape),
        "disparity": disparity.reshape(shape),
        "acc": acc.reshape(shape),
    }
