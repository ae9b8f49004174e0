"""One network's density and colour at given points, in chunks: what a grid update,
a mesh and its vertex colours read of a trained field."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxnerf.config import Config
from jaxnerf.nerf import volume_rendering
from jaxnerf.nerf.networks import Params, make_mlp, point_inputs, viewdir_inputs

# Points per call of the network (bounds the memory of a query).
_QUERY_CHUNK = 16384


def density_at(params: Params, points: jnp.ndarray, config: Config) -> jnp.ndarray:
    """The network's density (ReLU, no noise) at points [n, 3] -> [n] float32, in chunks.

    params: one network's parameters (e.g. init_params(...)["fine"]).
    Non-finite values (a diverging network) read as 0, so they cannot poison the grid.
    """
    mlp = make_mlp(config)
    count = points.shape[0]
    chunk = min(count, _QUERY_CHUNK)
    padded = -(-count // chunk) * chunk
    points = jnp.concatenate([points, jnp.zeros((padded - count, 3), points.dtype)])

    def query(piece: jnp.ndarray) -> jnp.ndarray:
        enc = point_inputs(piece, config)
        raw = mlp.apply({"params": params}, enc[:, None, :], None, density_only=True)
        return volume_rendering.density_from_raw(raw[:, 0])

    density = jax.lax.map(query, points.reshape(-1, chunk, 3)).reshape(-1)[:count]
    return jnp.where(jnp.isfinite(density), density, 0.0)


@functools.partial(jax.jit, static_argnames=("config",))
def color_at(
    params: Params, points: jnp.ndarray, directions: jnp.ndarray, config: Config
) -> jnp.ndarray:
    """The network's colour (after the sigmoid) at points seen along directions, in chunks.

    params: one network's parameters (e.g. init_params(...)["fine"]).
    points: [n, 3] float32 positions; directions: [n, 3] float32 unit view directions
      (the way a ray through the point travels; unused without use_viewdirs).
    config: a for_compile() config (static).
    Returns: [n, 3] float32 rgb in [0, 1]; non-finite values read as 0.
    """
    mlp = make_mlp(config)
    count = points.shape[0]
    chunk = min(count, _QUERY_CHUNK)
    padding = -(-count // chunk) * chunk - count
    points = jnp.concatenate([points, jnp.zeros((padding, 3), points.dtype)])
    directions = jnp.concatenate([directions, jnp.zeros((padding, 3), directions.dtype)])

    def query(piece: tuple[jnp.ndarray, jnp.ndarray]) -> jnp.ndarray:
        enc = point_inputs(piece[0], config)
        dirs_enc = None
        if config.use_viewdirs:
            dirs_enc = viewdir_inputs(piece[1], config)
        raw_rgb, _ = mlp.apply({"params": params}, enc[:, None, :], dirs_enc)
        return jax.nn.sigmoid(raw_rgb[:, 0])

    pieces = (points.reshape(-1, chunk, 3), directions.reshape(-1, chunk, 3))
    rgb = jax.lax.map(query, pieces).reshape(-1, 3)[:count]
    return jnp.where(jnp.isfinite(rgb), rgb, 0.0)
