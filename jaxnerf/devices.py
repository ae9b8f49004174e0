"""Data parallelism over every device of every process, with jax.sharding.

One code path for one device and many: a 1-D Mesh over all devices (axis "rays"),
each ray batch split along it, the parameters and Adam's moments replicated. XLA's
partitioner turns the mean over the batch into per-device partial sums and an
all-reduce of the gradients. The sharded store of the training rays that the
batches are drawn from is jaxnerf/training/ray_store.py.

Apart from `initialize`, `any_process` and `quiet_unless_main_process`, nothing
here does I/O; the apps call these.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import platform
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxnerf.config import Config
from jaxnerf.errors import ConfigError

RAYS_AXIS = "rays"


def initialize(config: Config) -> None:
    """Joins a multi-process run when --coordinator_address asks for one.

    Must run before anything touches a jax device. 'auto' lets jax detect the
    cluster (SLURM, Open MPI, ...); num_processes 0 and process_id -1 are left to
    that detection. CPU processes talk through gloo (jax's default on CPU).
    """
    address = config.coordinator_address
    if not address or jax.distributed.is_initialized():
        return
    kwargs: dict[str, Any] = {
        "num_processes": config.num_processes or None,
        "process_id": None if config.process_id < 0 else config.process_id,
    }
    if address != "auto":
        kwargs["coordinator_address"] = address
    try:
        jax.distributed.initialize(**kwargs)
    except (ValueError, RuntimeError, TypeError) as e:
        raise ConfigError(
            f"Could not start the multi-process run (--coordinator_address={address}, "
            f"--num_processes={config.num_processes}, --process_id={config.process_id}): {e}. "
            "Start one command per process with the same address and process count and a "
            "distinct --process_id, process 0 on the coordinator's host."
        ) from None


def is_main_process() -> bool:
    """Process 0 prints, writes logs, config.json and evaluation files."""
    return jax.process_index() == 0


def quiet_unless_main_process() -> None:
    """Sends the progress lines of processes other than 0 to /dev/null (errors stay)."""
    if not is_main_process():
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (lives as long as the process)


def any_process(flag: bool) -> bool:
    """Whether flag is true on some process (all processes must call it together)."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag, np.int32))))


def device_mesh(devices: list[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over the devices (default: all of every process), process-major.

    Ordering by process keeps each process's devices, and so its rows of a
    ray-sharded array, contiguous.
    """
    devices = jax.devices() if devices is None else devices
    ordered = sorted(devices, key=lambda d: (d.process_index, d.id))
    return Mesh(np.array(ordered), (RAYS_AXIS,))


def describe(mesh: Mesh) -> str:
    processes = len({d.process_index for d in mesh.devices.flat})
    return f"{mesh.size} {mesh.devices.flat[0].platform} device(s) in {processes} process(es)"


def check_divides(flag: str, value: int, mesh: Mesh) -> None:
    """Raises ConfigError unless the rays of a batch (or chunk) split evenly."""
    if value % mesh.size:
        lower = value // mesh.size * mesh.size
        higher = lower + mesh.size
        raise ConfigError(
            f"--{flag}={value} does not divide by the {describe(mesh)}: every device takes an "
            f"equal share of the rays. Use a multiple of {mesh.size}, e.g. "
            f"--{flag}={lower or higher} or --{flag}={higher}."
        )


def processes(mesh: Mesh) -> tuple[int, int]:
    """(process count, devices per process) of the mesh; equal shares are required."""
    process_of = [d.process_index for d in mesh.devices.flat]
    indices = sorted(set(process_of))
    if indices != list(range(len(indices))):
        raise ConfigError(f"The mesh must span processes 0..P-1, got {indices}.")
    devices_per_process = mesh.size // len(indices)
    if any(process_of.count(p) != devices_per_process for p in indices):
        raise ConfigError(f"Every process must bring as many devices ({describe(mesh)}).")
    return len(indices), devices_per_process


# Feature flags of native bfloat16 arithmetic in Linux's /proc/cpuinfo: x86's
# AVX512-BF16 and AMX-BF16, Arm's BF16 extension. Without them XLA emulates bfloat16
# matmuls, and --mixed_precision runs slower than float32.
BFLOAT16_CPU_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def free_memory_bytes(device: jax.Device | None = None) -> int:
    """Memory free for new buffers: the accelerator's own, or the host's on a CPU."""
    device = device or jax.devices()[0]
    stats = device.memory_stats() if device.platform != "cpu" else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 4 << 30  # No way to ask: assume a modest machine.


def _cpuinfo_fields(cpuinfo: str) -> list[tuple[str, str]]:
    """/proc/cpuinfo's text as (name, value) pairs, one per 'name : value' line."""
    pairs = []
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        pairs.append((name.strip(), value.strip()))
    return pairs


def _first_field(cpuinfo: str, name: str) -> str:
    """The first non-empty value of the field `name` in /proc/cpuinfo's text ('' if none)."""
    return next((v for n, v in _cpuinfo_fields(cpuinfo) if n == name and v), "")


def cpu_has_bfloat16(cpuinfo: str) -> bool | None:
    """Whether the CPU that /proc/cpuinfo's text `cpuinfo` describes multiplies
    bfloat16 natively; None when the text lists no feature flags."""
    fields = _cpuinfo_fields(cpuinfo)
    flags = {f for name, value in fields if name in ("flags", "Features") for f in value.split()}
    if not flags:
        return None
    return any(flag in flags for flag in BFLOAT16_CPU_FLAGS)


# Where Linux describes the CPU: its model name and feature flags.
CPUINFO = pathlib.Path("/proc/cpuinfo")


def cpuinfo_text() -> str:
    """CPUINFO's text, '' where it cannot be read (not Linux)."""
    try:
        return CPUINFO.read_text()
    except OSError:
        return ""


def cpu_model(cpuinfo: str) -> str:
    """The CPU's model name: /proc/cpuinfo's text's "model name", else what the
    platform module says."""
    named = _first_field(cpuinfo, "model name")
    return named or platform.processor() or platform.machine() or "unknown CPU"


def cpu_generation(cpuinfo: str) -> str:
    """x86's "cpu family" and "model" numbers in /proc/cpuinfo's text, as 'family 26
    model 2' ('' where it lists none): a virtual machine's model name can be as bare as
    'AMD EPYC', the same for CPUs years apart, and the numbers tell them apart."""
    family, model = _first_field(cpuinfo, "cpu family"), _first_field(cpuinfo, "model")
    if not (family.isdigit() and model.isdigit()):
        return ""
    return f"family {family} model {model}"


def machine() -> dict[str, Any]:
    """What a timed figure ran on, to be written beside it: the CPU model, its family
    and model numbers and whether it multiplies bfloat16 natively, the cores this
    process may use, jax's version and the devices."""
    cpuinfo = cpuinfo_text()
    return {
        "cpu_model": cpu_model(cpuinfo),
        "cpu_generation": cpu_generation(cpuinfo),
        "cpu_bfloat16": cpu_has_bfloat16(cpuinfo),
        "cpu_cores": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "jax": jax.__version__,
        "devices": [f"{d.platform}:{d.device_kind}" for d in jax.local_devices()],
    }


def machine_line(info: dict[str, Any]) -> str:
    """machine()'s dict as one line: 'AMD EPYC (family 26 model 2, bfloat16), 2 cores,
    jax 0.10.2' (records written before the family and bfloat16 were: the model alone)."""
    details = [info["cpu_generation"]] if info.get("cpu_generation") else []
    bfloat16 = info.get("cpu_bfloat16")
    if bfloat16 is not None:
        details.append("bfloat16" if bfloat16 else "no bfloat16")
    model = f"{info['cpu_model']} ({', '.join(details)})" if details else info["cpu_model"]
    return f"{model}, {info['cpu_cores']} cores, jax {info['jax']}"


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def by_rays(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(RAYS_AXIS))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Copies every leaf (the same value on every process) onto every mesh device."""
    sharding = replicated(mesh)

    def put(x):
        # The sharding itself, not one equivalent to it: jit keys its cache on the
        # arguments' shardings, and a step's outputs carry this one, so a first state
        # with another (a one-device array) would compile the train step twice.
        if isinstance(x, jax.Array) and x.sharding == sharding:
            return x
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])

    return jax.tree.map(put, tree)


def shard_rows(tree: Any, mesh: Mesh) -> Any:
    """Splits host arrays [rows, ...] (the same on every process) along rows over the mesh."""
    sharding = by_rays(mesh)

    def put(x):
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda i: host[i])

    return jax.tree.map(put, tree)


def constrain_groups(x: jnp.ndarray, mesh: Mesh) -> jnp.ndarray:
    """Traced: [num_groups, group, ...] split along its second (rays) axis."""
    spec = P(None, RAYS_AXIS, *([None] * (x.ndim - 2)))
    return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))


def constrain_replicated(tree: Any, mesh: Mesh) -> Any:
    """Traced: every leaf replicated on the mesh (parameters, moments, scalars)."""
    return jax.lax.with_sharding_constraint(tree, replicated(mesh))


def matmul_precision_scope(config: Config) -> contextlib.AbstractContextManager:
    """--matmul_precision, in force inside the context (a no-op on CPUs).

    JAX reads it when tracing and keys its compilation caches on it, so whatever is
    compiled inside uses it and nothing compiled outside does: training enters it for
    the run (the train step, validation renders) and for the evaluation at the end,
    the live viewer's render thread for its frames (it holds per thread).
    """
    precision = None if config.matmul_precision == "default" else config.matmul_precision
    return jax.default_matmul_precision(precision)
