"""Positional encoding gamma(p) of the NeRF paper."""

import jax.numpy as jnp


def encoded_size(input_dims: int, num_freqs: int, include_input: bool = True) -> int:
    """Feature count of `positional_encoding` for an input of `input_dims` values."""
    return input_dims * (int(include_input) + 2 * num_freqs)


def positional_encoding(x: jnp.ndarray, num_freqs: int, include_input: bool = True) -> jnp.ndarray:
    """Lifts coordinates to sines and cosines of octave frequencies.

    gamma(p) = (sin(2^k p), cos(2^k p)) for k = 0 .. num_freqs - 1, without the pi
    of the paper's formula, as in the paper's code.

    x: [..., D] float32, coordinates.
    num_freqs: L, the number of octaves; 0 gives the input alone.
    include_input: put x itself in front of the encoding (the paper's code does).
    Returns: [..., D * (include_input + 2 L)] float32, laid out as
      [x, sin(2^0 x), ..., sin(2^(L-1) x), cos(2^0 x), ..., cos(2^(L-1) x)],
      each block D wide.
    """
    parts = [x] if include_input else []
    if num_freqs > 0:
        freqs = 2.0 ** jnp.arange(num_freqs, dtype=x.dtype)
        scaled = (x[..., None, :] * freqs[:, None]).reshape(*x.shape[:-1], -1)
        # cos(t) = sin(t + pi/2): one sin over both halves is a single fused kernel.
        parts.append(jnp.sin(jnp.concatenate([scaled, scaled + 0.5 * jnp.pi], axis=-1)))
    return jnp.concatenate(parts, axis=-1)
