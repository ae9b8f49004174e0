"""Joining a Ray cluster, or starting the sweep's private one, without opening a door.

- Ray itself: 2.61 or later, the first release whose clusters all require Ray's token
  authentication; the sweep sets RAY_AUTH_MODE=token in any case, so that a cluster
  started without a token cannot be joined by it either.
- --ray_address=local: a cluster of the sweep's own, started in a temporary folder of
  its own (never /tmp/ray, its ray_current_cluster file or ~/.ray) with a token of its
  own, inside the loopback-only network namespace the sweep moved into before it did
  anything else (jaxnerf/hosts/private_network.py). Before any run starts, the sockets of
  the cluster's processes are read back: one that answers on an address other than
  loopback stops the sweep.
- host:port: the address is tried first with a time limit, so that a wrong or
  unreachable one ends in one error, not in Ray's retries.
"""

from __future__ import annotations

import os
import pathlib
import re
import secrets
import shutil
import socket
import tempfile
from typing import Any

from jaxnerf.errors import ConfigError
from jaxnerf.hosts import private_network as network

INSTALL_HINT = "--backend=ray needs Ray: pip install -e '.[ray]'"
MIN_RAY = (2, 61)
CONNECT_SECONDS = 10.0
_QUIET = dict(log_to_driver=False, logging_level="ERROR", configure_logging=True)


def ray_version(version: str) -> tuple[int, ...]:
    """'2.61.0' -> (2, 61, 0): the leading numbers of a release ('2.62.0rc1' -> (2, 62, 0))."""
    parts = []
    for piece in version.split(".")[:3]:
        digits = re.match(r"\d+", piece)
        if digits is None:
            break
        parts.append(int(digits.group()))
        if digits.group() != piece:
            break
    return tuple(parts)


def import_ray() -> Any:
    """Ray, where it is installed at a release with token authentication on every
    cluster; else one error saying what to install."""
    try:
        import ray
    except ImportError:
        raise ConfigError(f"{INSTALL_HINT} (it is not installed).") from None
    if ray_version(ray.__version__) < MIN_RAY:
        need = ".".join(map(str, MIN_RAY))
        raise ConfigError(
            f"--backend=ray needs Ray {need} or later (every cluster then requires Ray's "
            f"token authentication); this is Ray {ray.__version__}: pip install -e '.[ray]'."
        )
    return ray


def require_private_network() -> None:
    """Stops with one error unless this process is in a loopback-only namespace."""
    why = network.refusal()
    if why is not None:
        raise ConfigError(
            "--ray_address=local starts a cluster on this machine only inside a network "
            f"namespace that holds loopback alone, and none can be made here: {why}. "
            "Use --backend=local instead (the same results on one machine), or name a "
            "cluster you run with --ray_address=HOST:PORT (docs/sweeps.md, 'On a cluster')."
        )
    if not network.loopback_only():
        where = ", ".join(sorted(network.local_addresses("self")))
        if os.environ.get(network.STATE_VARIABLE) == "entered":
            raise ConfigError(
                "--ray_address=local: the network namespace made for the sweep holds "
                f"addresses beyond loopback ({where}), so no cluster was started. Use "
                "--backend=local, or name a cluster with --ray_address=HOST:PORT."
            )
        raise ConfigError(
            "--ray_address=local: this process is not in a loopback-only network "
            f"namespace (its addresses: {where}); run the sweep as `python -m "
            "jaxnerf.sweep`, which moves into one itself."
        )


class PrivateCluster:
    """The sweep's own cluster on this machine: its folder, its token; close() removes both."""

    def __init__(self) -> None:
        # Short: Ray's unix sockets live under it, and their paths are limited to 107.
        self.folder = pathlib.Path(tempfile.mkdtemp(prefix="jr", dir="/tmp"))
        self._environ: dict[str, str | None] = {}
        # A fresh token, whatever the environment names: a token there is another
        # cluster's, and so is an address.
        token = self.folder / "auth_token"
        fd = os.open(token, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32))
        self._set("RAY_AUTH_TOKEN_PATH", str(token))
        self._set("RAY_AUTH_TOKEN", None)
        self._set("RAY_ADDRESS", None)

    def _set(self, name: str, value: str | None) -> None:
        self._environ.setdefault(name, os.environ.get(name))
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value

    def start(self, ray: Any) -> None:
        # address="local" starts a new cluster and reads no ray_current_cluster file;
        # _temp_dir keeps its sessions, sockets and logs in the sweep's own folder.
        ray.init(
            address="local",
            _temp_dir=str(self.folder),
            _node_ip_address="127.0.0.1",
            include_dashboard=False,
            **_QUIET,
        )
        try:
            self.check_sockets()
        except BaseException:
            ray.shutdown()
            raise

    @staticmethod
    def check_sockets() -> None:
        """One error where a process of the cluster answers beyond loopback. Asked once
        it started and again once the probe tasks ran, right before the first run (its
        agents and workers open their ports a moment after the rest)."""
        exposed = [
            str(listener)
            for listener in network.listeners(network.descendants(os.getpid()))
            if listener.exposed()
        ]
        if exposed:
            raise ConfigError(
                "--ray_address=local: the private cluster answers beyond loopback, so no "
                f"run was started: {'; '.join(exposed)}."
            )

    def close(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
        for name, value in self._environ.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def check_reachable(address: str, seconds: float = CONNECT_SECONDS) -> None:
    """One error where nothing answers at address (host:port) within seconds."""
    host, sep, port = address.rpartition(":")
    if "://" in address or not sep or not port.isdigit():
        return  # 'auto' and Ray's own address forms (ray://...): Ray resolves them.
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=seconds):
            pass
    except OSError as e:
        raise ConfigError(
            f"--ray_address={address}: nothing answers there within {seconds:g} s "
            f"({e.strerror or e}). Start the cluster's head (`ray start --head`) or fix "
            "the address."
        ) from None


def connect(ray: Any, address: str) -> PrivateCluster | None:
    """Joins the cluster at address, or starts the private one for 'local' (returned,
    for close() after ray.shutdown()); every error is one ConfigError line."""
    os.environ["RAY_AUTH_MODE"] = "token"
    # Ray's C++ parts log warnings to stderr (how it found its address, ...).
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")
    private = None
    try:
        if address == "local":
            require_private_network()
            private = PrivateCluster()
            private.start(ray)
        else:
            check_reachable(address)
            ray.init(address=address, **_QUIET)
    except ConfigError:
        if private is not None:
            private.close()
        raise
    except Exception as e:  # Ray's own errors name the problem; keep them one line.
        if private is not None:
            private.close()
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ConfigError(f"--ray_address={address}: cannot connect to Ray: {first}") from None
    return private
