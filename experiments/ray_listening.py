"""Where a Ray head listens, with --node-ip-address=127.0.0.1 and without it.

    python -m experiments.ray_listening [--out=docs/ray_listening.json]

Makes a network namespace that holds loopback and one more interface (a veth pair, its
end at 192.0.2.10, a documentation address, with the default route: a machine on a
network, as far as Ray can tell, though nothing leaves the namespace), starts `ray
start --head` there twice (with --node-ip-address=127.0.0.1, then without), reads every
listening TCP socket of the head's processes from /proc, stops the head by its session
and writes a JSON record: which process answers on which addresses. A user who is not
root gets the namespace inside a user namespace of its own. docs/sweeps.md's security
paragraph quotes the record.
"""

from __future__ import annotations

import json
import os
import pathlib
import secrets
import shutil
import subprocess
import sys
import tempfile
import time

from absl import app, flags, logging

from experiments.local_cluster import RAY, session_pids, stop_session
from jaxnerf import devices
from jaxnerf.errors import ConfigError, run_main
from jaxnerf.hosts import private_network as network

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
OTHER_ADDRESS = "192.0.2.10"
_NAMESPACE = (
    "ip link add jn0 type veth peer name jn1 && ip addr add {address}/24 dev jn0 && "
    "ip link set jn0 up && ip link set jn1 up && ip link set lo up && "
    'ip route add default via 192.0.2.1 dev jn0 && exec "$0" "$@"'
)
_INSIDE = "JAXNERF_RAY_LISTENING_INSIDE"


def head_listeners(extra: list[str]) -> list[dict]:
    """Starts a head with the extra flags, reads its processes' sockets once it has
    started (and settled), stops it; one row per process and address it answers on."""
    folder = pathlib.Path(tempfile.mkdtemp(prefix="jr", dir="/tmp"))
    token = folder / "token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = dict(os.environ, RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token))
    log = open(folder / "head.log", "w")
    command = [RAY, "start", "--head", "--block", "--port=0", "--num-cpus=1",
               "--include-dashboard=false", "--disable-usage-stats",
               f"--temp-dir={folder}", *extra]  # fmt: skip
    head = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while "Ray runtime started" not in (folder / "head.log").read_text():
            if head.poll() is not None or time.monotonic() > deadline:
                raise ConfigError(f"ray start did not start: {(folder / 'head.log').read_text()}")
            time.sleep(0.2)
        time.sleep(3)  # The agents and the client server start a moment after.
        listeners = network.listeners(session_pids(head.pid))
        names = {
            listener.pid: _process_name(listener.pid, listener.process) for listener in listeners
        }
    finally:
        stop_session(head)
        log.close()
        shutil.rmtree(folder, ignore_errors=True)
    rows = {}
    for listener in listeners:
        process = names[listener.pid]
        key = (process, listener.bound, tuple(sorted(listener.reachable)))
        rows[key] = {
            "process": process,
            "bound": listener.bound,
            "reachable": sorted(listener.reachable),
            "exposed": listener.exposed(),
        }
    return sorted(rows.values(), key=lambda r: (r["process"], r["bound"]))


def _process_name(pid: int, comm: str) -> str:
    """The process's name, or for a Python process the script or module it runs."""
    if not comm.startswith("python"):
        return comm
    try:
        # Ray retitles some of its processes: the words may be split by spaces.
        args = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().decode().replace("\0", " ").split()
    except OSError:
        return comm
    for i, arg in enumerate(args):
        if arg == "-m" and i + 1 < len(args):
            return f"python -m {args[i + 1]}"
        if arg.endswith(".py"):
            return f"python {'/'.join(pathlib.Path(arg).parts[-2:])}"
    return comm


def measure() -> dict:
    import ray

    cases = {
        "--node-ip-address=127.0.0.1": head_listeners(["--node-ip-address=127.0.0.1"]),
        "no --node-ip-address": head_listeners([]),
    }
    return {
        "what": "the listening TCP sockets of a `ray start --head` (token authentication "
        "on) in a network namespace with loopback and one more interface",
        "interfaces": {"lo": "127.0.0.1", "jn0": OTHER_ADDRESS},
        "ray": ray.__version__,
        "machine": devices.machine(),
        "commit": subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=REPO_ROOT
        ).stdout.strip(),  # fmt: skip
        "command": "python -m experiments.ray_listening",
        "cases": cases,
    }


def define_flags() -> None:
    flags.DEFINE_string("out", "docs/ray_listening.json", "Where the JSON record goes.")


def main(argv: list[str]) -> None:
    if os.environ.get(_INSIDE) != "1":
        # Into a namespace of our own, with the second interface (root needs no user
        # namespace; anyone else gets one around it).
        user = [] if os.geteuid() == 0 else ["--user", "--map-root-user"]
        setup = _NAMESPACE.format(address=OTHER_ADDRESS)
        code = subprocess.run(
            ["unshare", *user, "--net", "--", "sh", "-c", setup, *sys.orig_argv],
            env=dict(os.environ, **{_INSIDE: "1"}),
        ).returncode
        sys.exit(code)
    logging.set_verbosity(logging.WARNING)
    record = measure()
    for case, rows in record["cases"].items():
        print(f"{case}:")
        for row in rows:
            mark = "  EXPOSED" if row["exposed"] else ""
            print(
                f"  {row['process']:<28} {row['bound']:<12} -> {', '.join(row['reachable'])}{mark}"
            )
    out = pathlib.Path(flags.FLAGS.out)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"-> {out}")


if __name__ == "__main__":
    define_flags()
    app.run(lambda argv: run_main(main, argv))
