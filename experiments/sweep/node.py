"""What a Ray task does on the node Ray picked: the storage probe, and one run's child.

These functions run inside Ray workers, which may be on other machines: they take
plain values (and the driver's stop board), touch only the run's folder and this node,
and return plain dicts. The driver side is experiments/sweep/ray_backend.py; it ships
this module by value, so a node needs jaxnerf installed but not this checkout.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading
from typing import Any

from experiments.sweep.child import child_env, run_logged
from experiments.sweep.locks import CpuSlots, RunLock

PROBE_DIR = ".probe"
_PR_SET_PDEATHSIG = 1


def _node_id() -> str:
    import ray

    return ray.get_runtime_context().get_node_id()


def describe_node(node_id: str, names: dict[str, str]) -> dict[str, str]:
    """{'id', 'name', 'host'}: Ray's node id, the node's name (ray start --node-name,
    else its address) and this machine's host name."""
    return {"id": node_id, "name": names.get(node_id, ""), "host": socket.gethostname()}


def node_label(node: dict[str, str]) -> str:
    """'second (3f2a91c0 on host)': how progress lines name a node."""
    name = node.get("name") or node.get("host", "?")
    return f"{name} ({node.get('id', '')[:8]} on {node.get('host', '?')})"


def probe(sweep_dir: str, token: str, cwd: str, paths: list[str]) -> dict[str, Any]:
    """Writes <sweep_dir>/.probe/<node id> holding token, for the driver to read back;
    reports whether cwd and each of paths (relative to cwd) exist here."""
    node_id = _node_id()
    result: dict[str, Any] = {"id": node_id, "host": socket.gethostname(), "error": None}
    result["cwd_missing"] = not os.path.isdir(cwd)
    base = pathlib.Path(cwd)
    result["missing"] = [p for p in paths if not (base / p).exists()]
    folder = base / sweep_dir / PROBE_DIR
    try:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / node_id
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(token)
        os.replace(tmp, path)
    except OSError as e:
        result["error"] = f"cannot write into {folder} there ({e.strerror or e})"
    return result


def _die_with_parent_fn(cores: list[int]):
    """The child's preexec function: pinned to its cores, and killed when the Ray worker
    that started it dies (its node lost), so that a retried run never has an orphan
    still training in its folder."""
    libc_name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(libc_name, use_errno=True) if libc_name else None

    def preexec() -> None:
        os.sched_setaffinity(0, cores)
        if libc is not None and sys.platform.startswith("linux"):
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)

    return preexec


def _machine_record(env: dict[str, str], cwd: str, cores: list[int]) -> dict[str, Any] | None:
    """devices.machine() as a child with the run's environment and cores sees it."""
    code = "import json; from jaxnerf import devices; print(json.dumps(devices.machine()))"
    try:
        out = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=120,
            preexec_fn=lambda: os.sched_setaffinity(0, cores),
        )
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


def run_child(spec: dict[str, Any], board: Any) -> dict[str, Any]:
    """Runs one child of a run (spec: command, log, run_dir, sweep_dir, cwd, cpus, env,
    node_names) on this node; {'returncode', 'seconds', 'busy', 'started', 'node',
    'machine'}. board is the driver's StopBoard: each stop request it counts becomes a
    SIGTERM to the child (the first makes a trainer checkpoint and exit)."""
    node = describe_node(_node_id(), spec["node_names"])
    run_dir = pathlib.Path(spec["cwd"]) / spec["run_dir"]
    result: dict[str, Any] = {"busy": False, "started": False, "node": node, "machine": None}
    with RunLock(run_dir) as lock:
        if not lock.acquired:
            return {**result, "busy": True, "returncode": 1, "seconds": 0.0}
        slots = CpuSlots(spec["cpus"])
        try:
            return _run_pinned(spec, board, node, result, lock.fd, slots)
        finally:
            slots.close()


def _run_pinned(
    spec: dict[str, Any],
    board: Any,
    node: dict[str, str],
    result: dict[str, Any],
    lock_fd: int,
    slots: CpuSlots,
) -> dict[str, Any]:
    """run_child's work once the run's lock and its cores are held."""
    import ray

    cwd = spec["cwd"]
    env = child_env(pathlib.Path(cwd) / spec["sweep_dir"], os.environ)
    env.update(spec["env"])
    # Ray sets OMP_NUM_THREADS to the task's CPUs; XLA sizes its pools by the
    # affinity set below, which is what makes the thread count N.
    command = [sys.executable, *spec["command"][1:]]
    where = f"node {node_label(node)}, cores {','.join(map(str, slots.cores))}"
    watching = threading.Event()

    def start(popen):
        try:
            stopping = ray.get(board.requests.remote(), timeout=30) > 0
        except Exception:  # No board to ask: the driver is gone or unreachable.
            stopping = False
        return None if stopping else popen()

    def watch(proc: subprocess.Popen) -> None:
        seen = 0
        while not watching.wait(0.5):
            try:
                requests = ray.get(board.requests.remote(), timeout=10)
            except Exception:  # The driver is gone: Ray ends this task soon.
                continue
            for _ in range(requests - seen):
                try:
                    proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    return
            seen = max(seen, requests)

    def on_start(proc: subprocess.Popen) -> None:
        result["started"] = True
        threading.Thread(target=watch, args=(proc,), daemon=True).start()

    try:
        returncode, seconds = run_logged(
            command,
            pathlib.Path(cwd) / spec["log"],
            env=env,
            where=where,
            cwd=cwd,
            pass_fds=(lock_fd, *slots.fds),
            # In the node's session, so that the node's processes lost together
            # take the trainer with them.
            new_session=False,
            preexec_fn=_die_with_parent_fn(slots.cores),
            start=start,
            on_start=on_start,
        )
    finally:
        watching.set()
    if returncode != 0 and result["started"]:
        result["machine"] = _machine_record(env, cwd, slots.cores)
    return {**result, "returncode": returncode, "seconds": seconds}
