"""A Ray cluster of several nodes on this machine, in a loopback-only network namespace,
for the tests and experiments/ray_cluster.py; and stopping processes by their session.

LocalCluster starts a head and nodes (`ray start --block`, each its own process
session, each with its CPUs and one `sweep_slot` resource per CPU) inside a network
namespace that holds only loopback (as root a network namespace, as any other user a
user namespace around one), so nothing they open is reachable from another machine
(Ray binds every interface whatever --node-ip-address says), with a fresh token of
their own. Where no namespace can be made it starts nothing (NoPrivateNetwork).
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time

from jaxnerf.hosts import private_network as network

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
RAY = str(pathlib.Path(sys.executable).parent / "ray")
# Holds the namespace the nodes are started in: it makes it (a fresh, single-threaded
# interpreter), says how, and waits to be killed.
_HOLDER = """
import signal, sys
sys.path.insert(0, sys.argv[1])
import private_network as network
try:
    how = network.enter_private_network()
except (network.PrivateNetworkError, OSError) as e:
    print("refused", e, flush=True)
    sys.exit(3)
print("ready", how, flush=True)
signal.pause()
"""


class NoPrivateNetwork(RuntimeError):
    """No loopback-only network namespace can be made on this machine."""


def session_pids(sid: int) -> list[int]:
    """Every live process of session sid (a `ray start` we made is its session leader)."""
    table = network.process_table()
    return [pid for pid, fields in table.items() if int(fields[3]) == sid and fields[0] != "Z"]


def kill_session(sid: int, sig: int = signal.SIGKILL) -> None:
    for pid in session_pids(sid):
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def stop_session(proc: subprocess.Popen) -> None:
    """SIGTERM to a `ray start --block` (it stops its node), then SIGKILL to whatever of
    its session is left."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass
    deadline = time.monotonic() + 10
    while session_pids(proc.pid) and time.monotonic() < deadline:
        kill_session(proc.pid)
        time.sleep(0.2)
    if proc.poll() is None:
        proc.kill()
        proc.wait()


class LocalCluster:
    """A head and nodes on this machine, in a loopback-only network namespace; `ns`
    prefixes a command to run it beside them, in that namespace; `env` holds their token.
    Raises NoPrivateNetwork where no such namespace can be made, and RuntimeError where
    the head does not start (having stopped what it started)."""

    def __init__(self, cpus_per_node: int = 1):
        self.cpus_per_node = cpus_per_node
        # Short: Ray's unix sockets live under it, and their paths are limited to 107.
        self.temp = pathlib.Path(tempfile.mkdtemp(prefix="jr", dir="/tmp"))
        token = self.temp / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.env = dict(
            os.environ,
            RAY_AUTH_TOKEN_PATH=str(token),
            # A lost node is declared dead within a few seconds, not half a minute.
            RAY_health_check_period_ms="500",
            RAY_health_check_timeout_ms="1000",
            RAY_health_check_failure_threshold="3",
            RAY_BACKEND_LOG_LEVEL="error",
            RAY_AUTH_MODE="token",
        )
        for other_clusters in ("RAY_ADDRESS", "RAY_AUTH_TOKEN"):
            self.env.pop(other_clusters, None)
        self.nodes: dict[str, subprocess.Popen] = {}
        self.holder = subprocess.Popen(
            # -I -S: nothing but the module is imported before the namespace is made.
            [sys.executable, "-I", "-S", "-c", _HOLDER, str(pathlib.Path(network.__file__).parent)],
            cwd=REPO_ROOT, stdout=subprocess.PIPE,
            text=True, start_new_session=True,
        )  # fmt: skip
        answer = self.holder.stdout.readline().strip()
        pid = self.holder.pid
        if answer == "ready a network namespace":
            self.ns = ["nsenter", f"--net=/proc/{pid}/ns/net", "--"]
        elif answer == "ready a user and network namespace":
            self.ns = ["nsenter", f"--target={pid}", "--user", "--net", "--preserve-credentials",
                       "--"]  # fmt: skip
        else:
            self.close()
            raise NoPrivateNetwork(
                f"cannot make a loopback-only network namespace: {answer.removeprefix('refused ')}"
            )
        try:
            self.address = self._start_head()
        except BaseException:
            self.close()
            raise

    def _start(self, name: str, args: list[str], prefix: list[str]) -> subprocess.Popen:
        log = open(self.temp / f"{name}.log", "w")
        slots = json.dumps({"sweep_slot": self.cpus_per_node})
        command = [*self.ns, *prefix, RAY, "start", "--block",
                   f"--num-cpus={self.cpus_per_node}", f"--resources={slots}",
                   f"--node-name={name}", "--disable-usage-stats",
                   "--include-log-monitor=false", *args]  # fmt: skip
        proc = subprocess.Popen(
            command, stdout=log, stderr=subprocess.STDOUT, env=self.env, start_new_session=True
        )
        self.nodes[name] = proc
        return proc

    def _wait_log(self, name: str, pattern: str) -> re.Match:
        deadline = time.monotonic() + 90
        text = ""
        while time.monotonic() < deadline:
            text = (self.temp / f"{name}.log").read_text()
            found = re.search(pattern, text)
            if found:
                return found
            if self.nodes[name].poll() is not None:
                break
            time.sleep(0.2)
        raise RuntimeError(f"node {name} did not start: {text[-2000:]}")

    def _start_head(self) -> str:
        args = ["--head", "--port=0", "--include-dashboard=false", f"--temp-dir={self.temp}"]
        self._start("head", args, [])
        return self._wait_log("head", r"--address='([^']+)'").group(1)

    def add_node(self, name: str, prefix: list[str] = ()) -> None:
        """Starts a node (prefix: a command that runs `ray start` in, e.g. a mount
        namespace of its own) and waits until it has joined."""
        self._start(name, [f"--address={self.address}"], list(prefix))
        self._wait_log(name, "Ray runtime started")

    def lose(self, name: str) -> None:
        """The node's machine gone: SIGKILL to every process of its session at once."""
        proc = self.nodes.pop(name)
        kill_session(proc.pid)
        proc.wait()

    def close(self) -> None:
        for proc in reversed(list(self.nodes.values())):
            stop_session(proc)
        self.nodes.clear()
        if self.holder.poll() is None:
            os.killpg(self.holder.pid, signal.SIGKILL)
            self.holder.wait()
        shutil.rmtree(self.temp, ignore_errors=True)
