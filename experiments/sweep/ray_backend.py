"""The Ray backend: each run's child process as a Ray task on the node Ray picks.

The driver (this process) still plans, decides what each run needs and writes every
record and report; Ray only places the children. A task runs the same command as the
local backend (experiments/sweep/node.py's run_child), with its output appended to the
run's log on storage every node sees, which the driver reads as it grows for the
progress lines. A task whose node is lost is retried elsewhere by Ray
(--ray_max_retries), and the retried trainer resumes from the run's newest checkpoint;
a child that exits with an error is an answer, not a fault, and is not retried.

Ray is an optional extra (`pip install -e '.[ray]'`): it is imported only here, only
when --backend=ray asks for it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import fcntl
import os
import pathlib
import secrets
import shutil
import socket
import struct
import sys
import tempfile
import threading
from collections.abc import Callable
from typing import Any

from experiments.sweep import node as node_tasks
from experiments.sweep.child import (
    PROGRESS_PREFIXES,
    child_env,
    forwarded_env,
    header_where,
)
from experiments.sweep.plan import Plan, Run
from experiments.sweep.runner import ChildResult
from jaxnerf.errors import ConfigError

INSTALL_HINT = "--backend=ray needs Ray: pip install -e '.[ray]'"
_CLONE_NEWNET = 0x40000000
_SIOCGIFFLAGS, _SIOCSIFFLAGS, _IFF_UP = 0x8913, 0x8914, 0x1


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(f"{INSTALL_HINT} (it is not installed).") from None
    return ray


def parse_resources(spec: str) -> dict[str, float]:
    """--ray_resources 'name=amount,name=amount' as Ray's custom resources of a run."""
    resources: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in spec.split(","))):
        name, sep, amount = item.partition("=")
        try:
            value = float(amount)
        except ValueError:
            value = -1.0
        if not sep or not name or value <= 0:
            raise ConfigError(
                f"--ray_resources: {item!r} is not NAME=AMOUNT with a positive amount "
                "(e.g. --ray_resources=gpu_a100=1,big_memory=1)."
            )
        resources[name.strip()] = value
    return resources


def enter_private_network() -> bool:
    """Moves this process into a network namespace of its own with only loopback up, so
    that the cluster it starts listens on 127.0.0.1 alone (Ray binds every interface
    whatever --node-ip-address says). Needs CAP_SYS_ADMIN (root); False where refused.
    Call it before any thread starts: namespaces belong to the calling thread."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name or not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    if libc.unshare(_CLONE_NEWNET) != 0:
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = struct.pack("16sH14x", b"lo", 0)
        flags = struct.unpack("16sH14x", fcntl.ioctl(s.fileno(), _SIOCGIFFLAGS, request))[1]
        fcntl.ioctl(s.fileno(), _SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | _IFF_UP))
    return True


@dataclasses.dataclass
class RayOptions:
    """The Ray flags of a sweep."""

    address: str = "local"
    cpus_per_run: int = 2
    gpus_per_run: float = -1  # -1: one a run where the cluster has GPUs, else none.
    max_retries: int = 3
    resources: dict[str, float] = dataclasses.field(default_factory=dict)


class _StopBoard:
    """Counts the driver's stop requests; the running tasks poll it."""

    def __init__(self) -> None:
        self.count = 0

    def request(self) -> int:
        self.count += 1
        return self.count

    def requests(self) -> int:
        return self.count


class _NoDriverLock:
    """The Ray backend's hold(): the task takes the run's flock on its node."""

    acquired = True
    fd = -1

    def __enter__(self) -> _NoDriverLock:
        return self

    def __exit__(self, *exc_info: object) -> None:
        pass


class RayBackend:
    """Children as Ray tasks; connect() first, close() at the end."""

    name = "ray"

    def __init__(self, plan: Plan, options: RayOptions):
        self.plan = plan
        self.options = options
        self.ray = import_ray()
        self.env = forwarded_env(child_env(plan.sweep_dir))
        self.cwd = os.getcwd()
        self.node_names: dict[str, str] = {}
        self.private_network = False
        self._lock = threading.Lock()
        self._running = 0
        self.board = None
        self.task = None
        self._token_dir = ""

    # -- the cluster ----------------------------------------------------------------

    def connect(self) -> str:
        """Joins (or, for 'local', starts) the cluster; a line saying which."""
        ray = self.ray
        quiet = dict(log_to_driver=False, logging_level="ERROR", configure_logging=True)
        address = self.options.address
        # Ray's C++ parts log warnings to stderr (how it found its address, ...).
        os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")
        try:
            if address == "local":
                self.private_network = enter_private_network()
                self._private_token()
                ray.init(
                    include_dashboard=False,
                    _node_ip_address="127.0.0.1",
                    **quiet,
                )
            else:
                ray.init(address=address, **quiet)
        except Exception as e:  # Ray's own errors name the problem; keep them one line.
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(f"--ray_address={address}: cannot connect to Ray: {first}") from None
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        # Shipped by value, so that nodes need jaxnerf installed but not this checkout.
        ray.cloudpickle.register_pickle_by_value(__import__("experiments"))
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.node_names = {n["NodeID"]: n.get("NodeName", "") for n in nodes}
        if self.options.gpus_per_run < 0:
            has_gpus = ray.cluster_resources().get("GPU", 0) > 0
            self.options.gpus_per_run = 1 if has_gpus else 0
        # On the driver's own node: a board on a node that is lost would take every
        # task's stop channel with it.
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        self.board = ray.remote(num_cpus=0)(_StopBoard).options(scheduling_strategy=here).remote()
        self.task = ray.remote(node_tasks.run_child).options(
            num_cpus=self.options.cpus_per_run,
            num_gpus=self.options.gpus_per_run,
            resources=self.options.resources or None,
            max_retries=self.options.max_retries,
            retry_exceptions=False,
        )
        where = "a private cluster on this machine" if address == "local" else address
        network = ""
        if address == "local":
            network = (
                ", listening on 127.0.0.1 only (a network namespace of its own)"
                if self.private_network
                else ", listening where Ray binds (no namespace of its own: not root)"
            )
        gpus = self.options.gpus_per_run
        return (
            f"Ray: {len(nodes)} node(s) of {where}{network}; each run "
            f"{self.options.cpus_per_run} CPU(s), {gpus:g} GPU(s)"
            + (f", {self.options.resources}" if self.options.resources else "")
        )

    def _private_token(self) -> None:
        """A token of its own for the private cluster (Ray's token authentication), in
        a folder only this user reads, so that it neither reads nor writes ~/.ray."""
        if "RAY_AUTH_TOKEN" in os.environ or "RAY_AUTH_TOKEN_PATH" in os.environ:
            return
        self._token_dir = tempfile.mkdtemp(prefix="jaxnerf-ray-")
        path = pathlib.Path(self._token_dir) / "auth_token"
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        os.environ["RAY_AUTH_TOKEN_PATH"] = str(path)

    def _fits(self, node: dict[str, Any]) -> bool:
        """Whether a node has the resources one run asks for (so runs may land there)."""
        have = node.get("Resources", {})
        need = {"CPU": self.options.cpus_per_run, "GPU": self.options.gpus_per_run}
        need.update(self.options.resources)
        return all(have.get(k, 0) >= v for k, v in need.items() if v > 0)

    def check_storage(self) -> None:
        """A probe task on every node that can take a run writes a file under the sweep
        folder, which this driver reads back; any node that cannot see the folder (or
        the working directory, or the scenes) stops the sweep with one error."""
        ray = self.ray
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        nodes = [n for n in ray.nodes() if n.get("Alive") and self._fits(n)]
        if not nodes:
            raise ConfigError(
                "No node of the Ray cluster has the resources of one run "
                f"({self.options.cpus_per_run} CPUs, {self.options.gpus_per_run:g} GPUs, "
                f"{self.options.resources or 'no custom resources'}): lower "
                "--ray_cpus_per_run / --ray_gpus_per_run or add nodes."
            )
        token = secrets.token_hex(16)
        sweep_dir = os.path.relpath(self.plan.sweep_dir, self.cwd)
        paths = sorted({r.config.data_dir for r in self.plan.runs if r.config.data_dir})
        probe = ray.remote(num_cpus=0)(node_tasks.probe)
        refs = {
            n["NodeID"]: probe.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote(sweep_dir, token, self.cwd, paths)
            for n in nodes
        }
        problems = []
        for node_id, ref in refs.items():
            label = node_tasks.node_label(
                {"id": node_id, "name": self.node_names.get(node_id, ""), "host": "?"}
            )
            try:
                report = ray.get(ref, timeout=120)
            except Exception as e:
                problems.append(f"node {label}: the probe task failed ({type(e).__name__})")
                continue
            label = node_tasks.node_label(
                {"id": node_id, "name": self.node_names.get(node_id, ""), **report}
            )
            mine = self.plan.sweep_dir / node_tasks.PROBE_DIR / node_id
            try:
                seen = mine.read_text() == token
            except OSError:
                seen = False
            if report["cwd_missing"]:
                problems.append(f"node {label} has no folder {self.cwd}")
            elif report["error"]:
                problems.append(f"node {label} {report['error']}")
            elif not seen:
                problems.append(
                    f"node {label} wrote its probe into another {self.plan.sweep_dir} "
                    "than this driver sees"
                )
            if report["missing"]:
                problems.append(f"node {label} has no {', '.join(report['missing'])}")
            mine.unlink(missing_ok=True)
        if problems:
            raise ConfigError(
                "The sweep folder must be on storage every node sees at the same path "
                f"(a shared filesystem): {'; '.join(problems)}. Nothing was trained."
            )

    def close(self) -> None:
        self.ray.shutdown()
        if self._token_dir:
            shutil.rmtree(self._token_dir, ignore_errors=True)
            os.environ.pop("RAY_AUTH_TOKEN_PATH", None)

    # -- the Backend protocol ---------------------------------------------------------

    def workers(self, plan: Plan) -> int:
        # Every run is submitted at once; Ray queues those the cluster has no room for.
        return len(plan.runs)

    def hold(self, run: Run) -> _NoDriverLock:
        return _NoDriverLock()

    def interrupt(self, first: bool) -> int:
        if self.board is not None:
            self.board.request.remote()
        with self._lock:
            return self._running

    def call(
        self,
        run: Run,
        command: list[str],
        log_path: pathlib.Path,
        held: Any,
        on_line: Callable[[str], None],
    ) -> ChildResult:
        ray = self.ray
        spec = {
            "command": command,
            "log": os.path.relpath(log_path, self.cwd),
            "run_dir": os.path.relpath(run.run_dir, self.cwd),
            "sweep_dir": os.path.relpath(self.plan.sweep_dir, self.cwd),
            "cwd": self.cwd,
            "cpus": max(1, int(round(self.options.cpus_per_run))),
            "env": self.env,
            "node_names": self.node_names,
        }
        offset = log_path.stat().st_size if log_path.exists() else 0
        ref = self.task.remote(spec, self.board)
        tail = _LogTail(log_path, offset)
        attempts = 0
        counted = False
        try:
            while True:
                done, _ = ray.wait([ref], timeout=0.5)
                for line in tail.new_lines():
                    where = header_where(line)
                    if where is not None:
                        attempts += 1
                        if attempts == 1:
                            on_line(f"running on {where}")
                            with self._lock:
                                self._running += 1
                                counted = True
                        else:
                            on_line(f"restarted on {where} (attempt {attempts}: its node was lost)")
                    elif line.startswith(PROGRESS_PREFIXES):
                        on_line(line)
                if done:
                    break
            try:
                answer = ray.get(ref)
            except Exception as e:
                # Retries spent, or the cluster gone: a fault, written where the sweep
                # reports a failure's last line.
                reason = str(e).strip().splitlines()[-1] if str(e).strip() else ""
                with open(log_path, "a") as log:
                    log.write(f"# Ray gave up on the task: {type(e).__name__}: {reason}\n")
                return ChildResult(1, 0.0)
        finally:
            if counted:
                with self._lock:
                    self._running -= 1
        if not answer["started"] and not answer["busy"]:
            return ChildResult(130, 0.0, started=False)
        return ChildResult(
            answer["returncode"],
            answer["seconds"],
            busy=answer["busy"],
            node=answer["node"],
            machine=answer["machine"],
        )


class _LogTail:
    """The lines a growing log gained since the last call (whole lines only)."""

    def __init__(self, path: pathlib.Path, offset: int):
        self.path = path
        self.offset = offset
        self.partial = ""

    def new_lines(self) -> list[str]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                chunk = f.read()
        except OSError:
            return []
        self.offset += len(chunk)
        text = self.partial + chunk.decode("utf-8", errors="replace")
        lines = text.split("\n")
        self.partial = lines.pop()
        return [line.rstrip() for line in lines]
