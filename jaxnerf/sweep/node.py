"""What a Ray task does on the node Ray picked: the storage probe, and one run's child.

These functions run inside Ray workers, which may be on other machines: they take
plain values (and the driver's stop board), touch only the run's folder and this node,
and return plain dicts. The driver side is jaxnerf/sweep/ray_backend.py; a node
imports this module from its own jaxnerf, installed as the driver's is (`pip install
'.[ray]'`).
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

from jaxnerf.runs import attempt_fence
from jaxnerf.sweep.child import child_env, launcher, run_logged
from jaxnerf.sweep.locks import CpuSlots

PROBE_DIR = ".probe"
# A running child whose task hears nothing from the driver's stop board for this long
# is asked to checkpoint and stop, as a stop request would.
BOARD_SILENCE_SECONDS = 60.0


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


def _machine_record(env: dict[str, str], cwd: str, cores: list[int]) -> dict[str, Any] | None:
    """devices.machine() as a child with the run's environment and cores sees it."""
    code = "import json; from jaxnerf import devices; print(json.dumps(devices.machine()))"
    try:
        out = subprocess.run(
            [*launcher(cores), sys.executable, "-c", code],
            env=env,
            cwd=cwd,
            capture_output=True,
            text=True,
            timeout=120,
        )
        return json.loads(out.stdout.strip().splitlines()[-1])
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


def run_child(spec: dict[str, Any], board: Any) -> dict[str, Any]:
    """Runs one child of a run (spec: command, log, run_dir, sweep_dir, cwd, cpus, env,
    node_names, attempt) on this node; {'returncode', 'seconds', 'started',
    'board_unreachable', 'node', 'machine'}. board is the driver's StopBoard: each stop
    request it counts becomes a SIGTERM to the child (the first makes a trainer
    checkpoint and exit). The driver
    holds the run's lock; this attempt writes into the run folder only while it is the
    run's current one (jaxnerf/runs/attempt_fence.py), and so does its child."""
    node = describe_node(_node_id(), spec["node_names"])
    # First of all: the driver watches this node for this attempt from now on.
    board.claim.remote(spec["attempt"], node["id"])
    result: dict[str, Any] = {
        "started": False, "board_unreachable": False, "node": node, "machine": None,
    }  # fmt: skip
    slots = CpuSlots(spec["cpus"])
    try:
        return _run_pinned(spec, board, node, result, slots)
    finally:
        slots.close()


def _run_pinned(
    spec: dict[str, Any], board: Any, node: dict[str, str], result: dict[str, Any],
    slots: CpuSlots,
) -> dict[str, Any]:  # fmt: skip
    """run_child's work once its cores are held."""
    import ray

    cwd = spec["cwd"]
    run_dir = pathlib.Path(cwd) / spec["run_dir"]
    attempt = spec["attempt"]  # Its id: number:token.
    env = child_env(pathlib.Path(cwd) / spec["sweep_dir"], os.environ)
    env.update(spec["env"])
    env[attempt_fence.ATTEMPT_VARIABLE] = attempt
    # Ray sets OMP_NUM_THREADS to the task's CPUs; XLA sizes its pools by the
    # affinity the launcher sets, which is what makes the thread count N.
    command = [sys.executable, *spec["command"][1:]]
    where = f"node {node_label(node)}, cores {','.join(map(str, slots.cores))}"
    watching = threading.Event()

    def start(popen):
        # Fails closed: a board that cannot be asked may hold a stop request.
        try:
            stopping = ray.get(board.requests.remote(), timeout=30) > 0
        except Exception:
            result["board_unreachable"] = True
            return None
        return None if stopping else popen()

    def watch(proc: subprocess.Popen) -> None:
        seen, heard = 0, time.monotonic()
        while not watching.wait(0.5):
            try:
                requests = ray.get(board.requests.remote(), timeout=10)
                heard = time.monotonic()
            except Exception:
                requests = seen
                if time.monotonic() - heard > BOARD_SILENCE_SECONDS:
                    # No word from the driver for so long: stop as it would ask.
                    requests = seen + 1
                    heard = time.monotonic()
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
            pass_fds=slots.fds,
            # In the node's session, so that the node's processes lost together
            # take the trainer with them; and killed when this worker dies.
            new_session=False,
            launch=launcher(slots.cores, die_with_parent=True),
            start=start,
            on_start=on_start,
            may_write=lambda: attempt_fence.is_current(run_dir, attempt),
        )
    finally:
        watching.set()
    if returncode not in (0, attempt_fence.STALE_EXIT_CODE) and result["started"]:
        result["machine"] = _machine_record(env, cwd, slots.cores)
    return {**result, "returncode": returncode, "seconds": seconds}
