"""The Ray backend: each run's child process as a Ray task on the node Ray picks.

The driver (this process) still plans, decides what each run needs, holds each run's
lock and writes every record and report; Ray only places the children. A task runs the
same command as the local backend (jaxnerf/sweep/node.py's run_child), with its
output appended to the run's log on storage every node sees, which the driver reads as
it grows for the progress lines.

Attempts. The driver, not Ray, starts a run again when Ray reports that its attempt's
process or node was lost (a lost or cut-off node, a crashed worker, Ray's memory
monitor), up to --ray_max_retries times; the new attempt resumes from the run's newest
checkpoint. Before each attempt the driver records its number in the run folder
(jaxnerf/runs/attempt_fence.py), and the attempt's task and trainer write into the
folder only while that number is current: a node that was only cut off and wakes up
later writes nothing. A child that exits with an error is an answer, not a fault, and is
not retried.

Joining or starting the cluster is jaxnerf/sweep/ray_connect.py's. Ray is an
optional extra (`pip install -e '.[ray]'`): it is imported only there and here, only
when --backend=ray asks for it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import secrets
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from jaxnerf.errors import ConfigError
from jaxnerf.runs import attempt_fence
from jaxnerf.sweep import node as node_tasks
from jaxnerf.sweep import ray_connect
from jaxnerf.sweep.child import PROGRESS_PREFIXES, child_env, forwarded_env, header_where
from jaxnerf.sweep.locks import RunLock
from jaxnerf.sweep.plan import Plan, Run
from jaxnerf.sweep.ray_attempts import Attempt, NodeDeclaredDead, retry_reason
from jaxnerf.sweep.runner import ChildResult

# The board's answer to a stop request: past this, the running tasks are cancelled.
BOARD_SECONDS = 5.0
# How often the driver asks Ray which nodes live, for the running attempts.
NODES_SECONDS = 2.0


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


@dataclasses.dataclass
class RayOptions:
    """The Ray flags of a sweep."""

    address: str = "local"
    cpus_per_run: int = 2
    gpus_per_run: float = -1  # -1: one a run where the cluster has GPUs, else none.
    max_retries: int = 3
    resources: dict[str, float] = dataclasses.field(default_factory=dict)


class _StopBoard:
    """Counts the driver's stop requests, which the running tasks poll; and holds the
    node each attempt's task started on, which it says first (before its log shows it),
    so that the driver can tell when an attempt's node is lost."""

    def __init__(self) -> None:
        self.count = 0
        self.claims: dict[str, str] = {}

    def claim(self, attempt: str, node_id: str) -> None:
        self.claims[attempt] = node_id

    def claimed(self, attempt: str) -> str:
        return self.claims.pop(attempt, "")

    def request(self) -> int:
        self.count += 1
        return self.count

    def requests(self) -> int:
        return self.count


class RayBackend:
    """Children as Ray tasks; connect() first, close() at the end."""

    name = "ray"

    def __init__(self, plan: Plan, options: RayOptions):
        self.plan = plan
        self.options = options
        self.ray = ray_connect.import_ray()
        self.env = forwarded_env(child_env(plan.sweep_dir))
        self.cwd = os.getcwd()
        self.node_names: dict[str, str] = {}
        self._lock = threading.Lock()
        self._running: dict[str, Any] = {}  # Run name -> the ref of its running attempt.
        self._stopping = False
        self._private: ray_connect.PrivateCluster | None = None
        self._alive: tuple[float, dict[str, bool]] = (-NODES_SECONDS, {})
        self._nodes_lock = threading.Lock()  # Its own: a stop request takes self._lock.
        self.board = None
        self.task = None

    # -- the cluster ----------------------------------------------------------------

    def connect(self) -> str:
        """Joins (or, for 'local', starts) the cluster; a line saying which."""
        address = self.options.address
        self._private = ray_connect.connect(self.ray, address)
        try:
            return self._prepare()
        except ConfigError:
            raise
        except Exception as e:  # Ray's own errors name the problem; keep them one line.
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise ConfigError(
                f"--ray_address={address}: the cluster answered but cannot run the sweep: {first}"
            ) from None

    def _prepare(self) -> str:
        """connect()'s work once Ray is joined: the nodes, the stop board, the task."""
        ray = self.ray
        address = self.options.address
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.node_names = {n["NodeID"]: n.get("NodeName", "") for n in nodes}
        if self.options.gpus_per_run < 0:
            has_gpus = ray.cluster_resources().get("GPU", 0) > 0
            self.options.gpus_per_run = 1 if has_gpus else 0
        # On the driver's own node: a board on a node that is lost would take every
        # task's stop channel with it.
        here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=False)
        self.board = ray.remote(num_cpus=0)(_StopBoard).options(scheduling_strategy=here).remote()
        # Ray retries nothing itself: the driver numbers and starts every attempt.
        self.task = ray.remote(node_tasks.run_child).options(
            num_cpus=self.options.cpus_per_run,
            num_gpus=self.options.gpus_per_run,
            resources=self.options.resources or None,
            max_retries=0,
            retry_exceptions=False,
        )
        where = (
            "a private cluster on this machine, listening on loopback only (a network "
            "namespace of its own)"
            if address == "local"
            else address
        )
        gpus = self.options.gpus_per_run
        return (
            f"Ray {ray.__version__}: {len(nodes)} node(s) of {where}, token authentication; "
            f"each run {self.options.cpus_per_run} CPU(s), {gpus:g} GPU(s)"
            + (f", {self.options.resources}" if self.options.resources else "")
        )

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
            problems += self._probe_problems(node_id, ref, token)
        if problems:
            raise ConfigError(
                "The sweep folder must be on storage every node sees at the same path "
                f"(a shared filesystem): {'; '.join(problems)}. Nothing was trained."
            )
        if self._private is not None:
            self._private.check_sockets()  # Its workers are up by now.

    def _probe_problems(self, node_id: str, ref: Any, token: str) -> list[str]:
        """What one node's probe found wrong (nothing: [])."""
        label = node_tasks.node_label(
            {"id": node_id, "name": self.node_names.get(node_id, ""), "host": "?"}
        )
        try:
            report = self.ray.get(ref, timeout=120)
        except Exception as e:
            return [f"node {label}: the probe task failed ({type(e).__name__})"]
        label = node_tasks.node_label(
            {"id": node_id, "name": self.node_names.get(node_id, ""), **report}
        )
        mine = self.plan.sweep_dir / node_tasks.PROBE_DIR / node_id
        try:
            seen = mine.read_text() == token
        except OSError:
            seen = False
        problems = []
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
        return problems

    def close(self) -> None:
        self.ray.shutdown()
        if self._private is not None:
            self._private.close()
            self._private = None

    # -- the Backend protocol ---------------------------------------------------------

    def workers(self, plan: Plan) -> int:
        # Every run is submitted at once; Ray queues those the cluster has no room for.
        return len(plan.runs)

    def hold(self, run: Run) -> RunLock:
        # The driver's lock, as locally: taken before anything is written into the
        # folder, and held while any attempt of the run may be running.
        return RunLock(run.run_dir)

    def interrupt(self, first: bool) -> int:
        with self._lock:
            self._stopping = True
            running = dict(self._running)
        try:
            self.ray.get(self.board.request.remote(), timeout=BOARD_SECONDS)
        except Exception:
            # The board cannot be reached: stop the tasks rather than let them train
            # on. Their trainers die with their workers; each run resumes from its
            # newest checkpoint.
            for ref in running.values():
                try:
                    self.ray.cancel(ref, force=True)
                except Exception:
                    pass
        return len(running)

    def call(
        self,
        run: Run,
        command: list[str],
        log_path: pathlib.Path,
        held: Any,
        on_line: Callable[[str], None],
    ) -> ChildResult:
        seconds: list[float] = []
        reason, failure, answer = "", "", None
        try:
            for number in range(1, self.options.max_retries + 2):
                try:
                    attempt = attempt_fence.new_attempt(
                        run.run_dir, driver=f"{socket.gethostname()}:{os.getpid()}"
                    )
                except OSError as e:
                    failure = f"cannot record its attempt in {run.run_dir} ({e.strerror or e})"
                    break
                outcome = self._attempt(run, command, log_path, attempt, number, reason, on_line)
                seconds.append(outcome.seconds)
                action, text = self._verdict(outcome)
                if action == "keep":
                    answer = outcome.answer
                    break
                failure = text
                if action == "fail" or number > self.options.max_retries or self._stopping:
                    break
                reason = text
        finally:
            with self._lock:
                self._running.pop(run.name, None)
        ran = any(s > 0 for s in seconds)
        if answer is not None:
            started = answer["started"] or ran
            if not started:
                return ChildResult(130, 0.0, started=False)
            return ChildResult(answer["returncode"], sum(seconds), node=answer["node"],
                               machine=answer["machine"], attempt_seconds=seconds)  # fmt: skip
        if self._stopping:
            return ChildResult(130, sum(seconds), started=ran, attempt_seconds=seconds)
        # Retries spent, or a fault no retry mends: written where the sweep reports a
        # failure's last line.
        with open(log_path, "a") as log:
            log.write(f"# Ray gave up on the run after {len(seconds)} attempt(s): {failure}\n")
        return ChildResult(1, sum(seconds), attempt_seconds=seconds)

    def _verdict(self, outcome: Attempt) -> tuple[str, str]:
        """What to do after an attempt: ('keep', '') its answer; ('retry', why) it, its
        process or node lost; ('fail', why) without another attempt."""
        answer = outcome.answer
        if answer is not None:
            if not answer["started"] and answer.get("board_unreachable") and not self._stopping:
                return "retry", "its node could not reach the driver's stop board"
            if answer["started"] and answer["returncode"] == attempt_fence.STALE_EXIT_CODE:
                # The driver's current attempt fenced itself: its record was unreadable.
                return "retry", "it could not read its attempt record"
            return "keep", ""
        alive = self._node_alive(outcome.node_id, fresh=True) if outcome.node_id else None
        why = retry_reason(outcome.error, self.ray.exceptions, alive)
        if why is not None:
            return "retry", why
        text = str(outcome.error).strip()
        return "fail", f"{type(outcome.error).__name__}: {text.splitlines()[-1] if text else ''}"

    def _node_alive(self, node_id: str, fresh: bool = False) -> bool:
        """Whether Ray counts the node alive (asked at most every NODES_SECONDS); True
        where Ray cannot be asked, so that no attempt is given up on a guess."""
        with self._nodes_lock:
            asked, alive = self._alive
            if fresh or time.monotonic() - asked >= NODES_SECONDS:
                try:
                    alive = {n["NodeID"]: bool(n.get("Alive")) for n in self.ray.nodes()}
                except Exception:
                    return True
                self._alive = (time.monotonic(), alive)
        return alive.get(node_id, False)

    def _attempt(
        self,
        run: Run,
        command: list[str],
        log_path: pathlib.Path,
        attempt: str,
        number: int,
        reason: str,
        on_line: Callable[[str], None],
    ) -> Attempt:
        """Runs attempt number `number` of the run's child (attempt_fence's id `attempt`)
        as a task and follows its log until it ends."""
        spec = {
            "command": command,
            "log": os.path.relpath(log_path, self.cwd),
            "run_dir": os.path.relpath(run.run_dir, self.cwd),
            "sweep_dir": os.path.relpath(self.plan.sweep_dir, self.cwd),
            "cwd": self.cwd,
            "cpus": max(1, int(round(self.options.cpus_per_run))),
            "env": self.env,
            "node_names": self.node_names,
            "attempt": attempt,
        }
        tail = _LogTail(log_path, log_path.stat().st_size if log_path.exists() else 0)
        ref = self.task.remote(spec, self.board)
        with self._lock:
            self._running[run.name] = ref
        began, node_id, asked = None, "", time.monotonic()
        while True:
            done, _ = self.ray.wait([ref], timeout=0.5)
            if not node_id and time.monotonic() - asked >= NODES_SECONDS:
                asked = time.monotonic()
                try:
                    node_id = self.ray.get(self.board.claimed.remote(attempt), timeout=5)
                except Exception:
                    pass
            for line in tail.new_lines():
                where = header_where(line)
                if where is not None and began is None:
                    began = time.monotonic()
                    node_id = self._node_id(where)
                    on_line(
                        f"running on {where}"
                        if number == 1
                        else f"restarted on {where} (attempt {number}: {reason})"
                    )
                elif line.startswith(PROGRESS_PREFIXES):
                    on_line(line)
            if done:
                break
            if node_id and not self._node_alive(node_id):
                # Ray fails no task of a node that stopped answering: give the attempt
                # up (the next one's number fences it) and cancel what can be.
                try:
                    self.ray.cancel(ref, force=True)
                except Exception:
                    pass
                error = NodeDeclaredDead(f"node {node_id[:8]} is dead to Ray")
                seconds = 0.0 if began is None else time.monotonic() - began
                return Attempt(None, error, seconds, node_id)
        seconds = 0.0 if began is None else time.monotonic() - began
        try:
            answer = self.ray.get(ref)
        except Exception as e:
            return Attempt(None, e, seconds, node_id)
        return Attempt(answer, None, answer.get("seconds", seconds), node_id)

    def _node_id(self, where: str) -> str:
        """The node id a log header's place names ('node NAME (3f2a91c0 on host), ...');
        the cluster is asked again for a node that joined after the sweep started."""
        for fresh in (False, True):
            if fresh:
                try:
                    nodes = self.ray.nodes()
                except Exception:
                    return ""
                self.node_names.update({n["NodeID"]: n.get("NodeName", "") for n in nodes})
            for node_id in list(self.node_names):
                if f"({node_id[:8]} on " in where:
                    return node_id
        return ""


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
