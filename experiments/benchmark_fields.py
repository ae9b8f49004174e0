"""experiments/benchmark.py's encodings and networks alone, per point: the positional
encoding (and the plain one with jnp.sin), the hash encoding (its custom backward, jax's
autodiff of it, a point-major gather), the networks and both fields whole, forward and
with their gradients."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmark_timing import (
    median_seconds,
    preset_config,
)
from jaxnerf import config as config_lib
from jaxnerf.nerf import encoding, hash_encoding, networks, rays, reference
from jaxnerf.training import train_step


def _seconds_per_call(fn, args: tuple, repeats: int) -> float:
    """Median seconds of the jitted fn(*args) after a compiling call."""
    compiled = jax.jit(fn)
    jax.block_until_ready(compiled(*args))
    return median_seconds(lambda: compiled(*args), repeats)


def _with_gradient(fn, argnum: int):
    """fn's output, and the gradient of its inner product with a fixed cotangent
    (ones) with respect to argument argnum: what a train step's backward pass costs."""

    def forward_backward(*args):
        def of_one(x):
            return fn(*args[:argnum], x, *args[argnum + 1 :])

        out, pullback = jax.vjp(of_one, args[argnum])
        return out, pullback(jax.tree.map(jnp.ones_like, out))

    return forward_backward


def _per_point(fn, args_of, count: int, repeats: int, gradient_of: int | None) -> dict:
    """fn timed on count // 4 and on count points (args_of(n): its arguments): the
    slope, ns per point, and the rest, ms per call (what does not grow with the
    points, e.g. a table-sized gradient's zeros); forward alone, and with the gradient
    of argument gradient_of (None: forward only)."""
    sizes = (count // 4, count)
    variants = {"forward": fn}
    if gradient_of is not None:
        variants["forward_backward"] = _with_gradient(fn, gradient_of)
    figures = {}
    for name, variant in variants.items():
        small, large = (_seconds_per_call(variant, args_of(n), repeats) for n in sizes)
        slope = max(large - small, 0.0) / (sizes[1] - sizes[0])
        figures[f"{name}_ns_per_point"] = 1e9 * slope
        figures[f"{name}_fixed_ms"] = 1e3 * max(large - slope * sizes[1], 0.0)
    return figures


def _point_major_encoding(points, table, grid: hash_encoding.HashGrid):
    """The same hash encoding with the gather laid out [n, L, 8] (points outermost) and
    summed over the corners at once, differentiated by jax (the layout compared)."""
    indices, weights = hash_encoding.corner_indices_and_weights(points, grid)
    indices, weights = jnp.transpose(indices, (2, 0, 1)), jnp.transpose(weights, (2, 0, 1))
    corners = table[indices]  # [n, L, 8, F]
    features = jnp.sum(corners * weights[..., None], axis=2)
    return features.reshape(points.shape[0], -1)


def _autodiff_encoding(points, table, grid: hash_encoding.HashGrid):
    """The module's forward pass, differentiated by jax instead of its custom backward."""
    indices, weights = hash_encoding.corner_indices_and_weights(points, grid)
    return hash_encoding._interpolate(table, indices, weights)


def _encoding_points(count: int, box, seed: int = 3) -> jnp.ndarray:
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(box[0], box[1], (count, 3)), jnp.float32)


def time_hash_encodings(config: config_lib.Config, count: int, repeats: int) -> dict:
    """The hash encoding of config per point (forward; forward with the table's
    gradient), with the custom backward, jax's autodiff, and the point-major gather."""
    grid = networks.hash_grid(config)
    points = _encoding_points(count, grid.box)
    table = networks.hash_table_init(jax.random.key(0), (grid.num_entries, grid.features_per_level))
    variants = {
        "hash_encoding": hash_encoding.hash_encoding,
        "hash_encoding:autodiff": _autodiff_encoding,
        "hash_encoding:point_major": _point_major_encoding,
    }
    report = {}
    for name, encode in variants.items():
        fn = functools.partial(lambda t, p, e: e(p, t, grid), e=encode)
        report[name] = _per_point(fn, lambda n: (table, points[:n]), count, repeats, 0)
        report[name].update(
            levels=grid.num_levels, table_rows=grid.num_entries, dense_levels=sum(grid.dense)
        )
    return report


def time_networks(config: config_lib.Config, count: int, repeats: int) -> dict:
    """config's whole field (encoding and MLP) per point, forward and with the
    parameters' gradient, and for the positional encoding the encoding and the MLP
    alone; the view direction is encoded once per point, as on packed samples."""
    params = next(iter(train_step.init_state(config).params.values()))
    mlp = networks.make_mlp(config)
    points = _encoding_points(count, config.grid_bounds)
    directions = rays.unit_vectors(_encoding_points(count, ((-1, -1, -1), (1, 1, 1)), 4))
    dirs_enc = networks.viewdir_inputs(directions, config)

    def field(params, points, dirs):
        inputs = networks.point_inputs(points, config)[:, None, :]
        return mlp.apply({"params": params}, inputs, dirs if config.use_viewdirs else None)

    def field_args(n: int) -> tuple:
        return params, points[:n], dirs_enc[:n]

    report = {f"field_{config.encoding}": _per_point(field, field_args, count, repeats, 0)}
    if config.encoding != "positional":
        return report
    encode = functools.partial(
        encoding.positional_encoding,
        num_freqs=config.num_freqs_xyz,
        include_input=config.include_input,
    )
    report["positional_encoding"] = _per_point(
        encode, lambda n: (points[:n],), count, repeats, None
    )
    # The same encoding with jnp.sin and jnp.cos per element (the plain reference's):
    # why encoding.sin_cos exists, measured beside it on the machine at hand.
    plain = functools.partial(
        reference.encode, num_freqs=config.num_freqs_xyz, include_input=config.include_input
    )
    report["positional_encoding:jnp_sin"] = _per_point(
        plain, lambda n: (points[:n],), count, repeats, None
    )
    encoded = encode(points)

    def mlp_alone(params, encoded, dirs):
        return mlp.apply({"params": params}, encoded[:, None, :], dirs)

    report["mlp_positional"] = _per_point(
        mlp_alone, lambda n: (params, encoded[:n], dirs_enc[:n]), count, repeats, 0
    )
    return report


def time_encodings(
    count: int, repeats: int, hash_preset: str, positional_preset: str, batch_size: int
) -> dict:
    """The encodings and networks of the hash preset and the positional one, each
    printed."""
    hash_config = preset_config(hash_preset, batch_size)
    positional_config = preset_config(positional_preset, batch_size)
    report = time_hash_encodings(hash_config, count, repeats)
    report.update(time_networks(positional_config, count, repeats))
    report.update(time_networks(hash_config, count, repeats))
    for name, entry in report.items():
        figures = "; ".join(
            f"{part.replace('_', ' ')} {entry[part + '_ns_per_point']:.1f} ns/point "
            f"+ {entry[part + '_fixed_ms']:.2f} ms/call"
            for part in ("forward", "forward_backward")
            if part + "_ns_per_point" in entry
        )
        print(f"[encodings {name}] {figures}", flush=True)
    return report
