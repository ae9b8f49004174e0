"""What every part of experiments/benchmark.py times with: medians of calls, the matmul
peak sampled beside each timing, XLA's FLOP count, the presets and synthetic rays."""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxnerf import config as config_lib
from jaxnerf import config_flags
from jaxnerf.nerf import rays

EXPERIMENTS = pathlib.Path(__file__).resolve().parent


def median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return float(np.median(times))


class PeakProbe:
    """The dense matmul peak as jax sees it: the median GFLOP/s of a square matmul.

    The timed work takes a short sample right after each of its repeats, so every
    timing is paired with a peak measured at the same moment: a shared machine's speed
    drifts by a fifth within minutes, which moves a fraction against a peak measured
    minutes apart more than most speed-ups do.
    """

    def __init__(self, size: int = 2048):
        self.size = size
        self._operands: dict = {}

    def sample(self, dtype, repeats: int = 3) -> float:
        if dtype not in self._operands:
            rng = np.random.default_rng(0)
            a = jnp.asarray(rng.random((self.size, self.size)), dtype)
            b = jnp.asarray(rng.random((self.size, self.size)), dtype)
            matmul = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=jnp.float32))
            jax.block_until_ready(matmul(a, b))
            self._operands[dtype] = (matmul, a, b)
        matmul, a, b = self._operands[dtype]
        return 2 * self.size**3 / median_seconds(lambda: matmul(a, b), repeats) / 1e9


PROBE = PeakProbe()


def matmul_peak(dtype, repeats: int = 10) -> float:
    """Median GFLOP/s of a 2048-square matmul (the machine's dense peak as jax sees it)."""
    return PROBE.sample(dtype, repeats)


def timed_with_peak(fn, repeats: int, flops: float, dtype) -> dict:
    """Median seconds of fn, and the median over repeats of its GFLOP/s divided by the
    peak sampled right after it."""
    times, fractions = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
        fractions.append(flops / times[-1] / 1e9 / PROBE.sample(dtype))
    return {"seconds": float(np.median(times)), "paired_fraction": float(np.median(fractions))}


def preset_config(name: str, batch_size: int) -> config_lib.Config:
    values = config_flags.read_flagfile(EXPERIMENTS / f"{name}.flags")
    return dataclasses.replace(config_lib.Config(**values), batch_size=batch_size).for_compile()


def synthetic_rays(num_rays: int, seed: int = 0) -> rays.Rays:
    """Rays from a sphere of radius 4 towards the origin, as in the Blender scenes."""
    rng = np.random.default_rng(seed)
    origins = rng.normal(size=(num_rays, 3))
    origins = 4.0 * origins / np.linalg.norm(origins, axis=-1, keepdims=True)
    directions = -origins / 4.0 + 0.2 * rng.normal(size=(num_rays, 3))
    directions = directions.astype(np.float32)
    return rays.Rays(
        jnp.asarray(origins, jnp.float32),
        jnp.asarray(directions),
        rays.unit_vectors(jnp.asarray(directions)),
    )


def xla_flops(compiled) -> float:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):  # Older jax returns one dict per program.
        analysis = analysis[0]
    return float(analysis.get("flops", float("nan")))
