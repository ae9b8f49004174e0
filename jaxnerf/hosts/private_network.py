"""A private network for a Ray cluster on one machine, and what its processes listen on.

Ray binds its GCS and raylet ports to every interface whatever --node-ip-address says,
so the only way to keep a cluster on one machine unreachable from others is a network
namespace that holds loopback alone. Root makes one directly (CLONE_NEWNET); any other
user makes a user namespace around it (CLONE_NEWUSER | CLONE_NEWNET, as `unshare -Urn`
does), where the kernel allows it. Both need a single-threaded process, so the sweep
starts its namespace by executing itself again through `private_exec` before it has
done anything else.

This module imports the standard library alone: it runs first in that new process.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import fcntl
import ipaddress
import os
import pathlib
import socket
import struct
import sys

_CLONE_NEWUSER = 0x10000000
_CLONE_NEWNET = 0x40000000
_SIOCGIFFLAGS, _SIOCSIFFLAGS, _IFF_UP = 0x8913, 0x8914, 0x1
_TCP_LISTEN = "0A"

# Set by private_exec for the process it executes: "entered" or "refused: <why>".
STATE_VARIABLE = "JAXNERF_PRIVATE_NETWORK"


class PrivateNetworkError(Exception):
    """No loopback-only network namespace could be made here; the message says why."""


def _libc() -> ctypes.CDLL:
    if not sys.platform.startswith("linux"):
        raise PrivateNetworkError("network namespaces are Linux's, and this is not Linux")
    name = ctypes.util.find_library("c")
    if not name:
        raise PrivateNetworkError("the C library, which makes namespaces, was not found")
    return ctypes.CDLL(name, use_errno=True)


def _bring_loopback_up() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        request = struct.pack("16sH14x", b"lo", 0)
        flags = struct.unpack("16sH14x", fcntl.ioctl(s.fileno(), _SIOCGIFFLAGS, request))[1]
        fcntl.ioctl(s.fileno(), _SIOCSIFFLAGS, struct.pack("16sH14x", b"lo", flags | _IFF_UP))


def _map_own_ids() -> None:
    """Inside a new user namespace: this user's uid and gid map to themselves, so files
    keep their owner, and the programs it executes there keep no capabilities."""
    uid, gid = os.getuid(), os.getgid()
    pathlib.Path("/proc/self/setgroups").write_text("deny")
    pathlib.Path("/proc/self/uid_map").write_text(f"{uid} {uid} 1")
    pathlib.Path("/proc/self/gid_map").write_text(f"{gid} {gid} 1")


def enter_private_network() -> str:
    """Moves this (single-threaded) process into a network namespace of its own with
    only loopback up; how ('a network namespace' or 'a user and network namespace').
    Raises PrivateNetworkError saying why where the kernel refuses both."""
    libc = _libc()
    uid_before = os.getuid()
    if libc.unshare(_CLONE_NEWNET) == 0:
        _bring_loopback_up()
        return "a network namespace"
    root_error = os.strerror(ctypes.get_errno())
    if libc.unshare(_CLONE_NEWUSER | _CLONE_NEWNET) != 0:
        errno = ctypes.get_errno()
        why = os.strerror(errno)
        hint = ""
        for setting, off in (
            ("user/max_user_namespaces", "0"),
            ("kernel/unprivileged_userns_clone", "0"),
            ("kernel/apparmor_restrict_unprivileged_userns", "1"),
        ):
            path = pathlib.Path("/proc/sys") / setting
            if path.exists() and path.read_text().strip() == off:
                hint = f" ({setting.replace('/', '.')} is {off})"
                break
        raise PrivateNetworkError(
            f"this process (uid {uid_before}) may not make a network namespace "
            f"({root_error}: that needs CAP_SYS_ADMIN) nor a user namespace around one "
            f"({why}{hint})"
        )
    _map_own_ids()
    _bring_loopback_up()
    return "a user and network namespace"


def private_exec(argv: list[str]) -> None:
    """Executes argv (an interpreter command line) again, in a loopback-only namespace
    made by a fresh interpreter; where none can be made, executes it all the same with
    STATE_VARIABLE saying why, so that the program's own error reports it. Never
    returns."""
    # This file's folder first on the path of an interpreter that imports nothing else
    # (-I -S): no thread starts before the namespace is made.
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import private_network; "
        "private_network._enter_and_exec(sys.argv[2:])"
    )
    here = str(pathlib.Path(__file__).resolve().parent)
    os.execv(sys.executable, [sys.executable, "-I", "-S", "-c", code, here, *argv])


def _enter_and_exec(argv: list[str]) -> None:
    try:
        enter_private_network()
        os.environ[STATE_VARIABLE] = "entered"
    except (PrivateNetworkError, OSError) as e:
        os.environ[STATE_VARIABLE] = f"refused: {e}"
    os.execv(sys.executable, [sys.executable, *argv])


def refusal() -> str | None:
    """Why private_exec could make no namespace for this process; None if it did or
    was not asked."""
    state = os.environ.get(STATE_VARIABLE, "")
    return state.removeprefix("refused: ") if state.startswith("refused: ") else None


def interfaces(pid: int | str = "self") -> list[str]:
    """The network interfaces of the namespace process pid is in."""
    lines = pathlib.Path(f"/proc/{pid}/net/dev").read_text().splitlines()[2:]
    return [line.split(":", 1)[0].strip() for line in lines if ":" in line]


def loopback_only(pid: int | str = "self") -> bool:
    """Whether every address of process pid's network namespace is a loopback one (a
    fresh namespace may hold tunnel devices too, where their modules are loaded, but
    they have no address)."""
    try:
        addresses = local_addresses(pid)
    except OSError:
        return False
    return all(ipaddress.ip_address(a).is_loopback for a in addresses)


def local_addresses(pid: int | str) -> set[str]:
    """Every address of process pid's network namespace (what a socket bound to the
    wildcard address answers on): IPv4 from the routing trie, IPv6 from if_inet6."""
    addresses = set()
    trie = pathlib.Path(f"/proc/{pid}/net/fib_trie").read_text().splitlines()
    for previous, line in zip(trie, trie[1:], strict=False):
        if line.strip().startswith("/32 host LOCAL"):
            addresses.add(previous.strip().split()[-1])
    inet6 = pathlib.Path(f"/proc/{pid}/net/if_inet6")
    if inet6.exists():
        for line in inet6.read_text().splitlines():
            raw = line.split()[0]
            addresses.add(str(ipaddress.IPv6Address(bytes.fromhex(raw))))
    return addresses


@dataclasses.dataclass(frozen=True)
class Listener:
    """One listening TCP socket of a process, and the addresses it answers on."""

    pid: int
    process: str
    bound: str
    port: int
    reachable: frozenset[str]

    def exposed(self) -> bool:
        """Whether it answers on an address other than loopback."""
        return any(not ipaddress.ip_address(a).is_loopback for a in self.reachable)

    def __str__(self) -> str:
        where = ",".join(sorted(self.reachable)) or "no address"
        return f"{self.process} (pid {self.pid}) on {self.bound}:{self.port} (reaches {where})"


def _address(hex_address: str) -> str:
    raw = bytes.fromhex(hex_address)
    if len(raw) == 4:
        return str(ipaddress.IPv4Address(raw[::-1]))
    # /proc/net/tcp6 writes the address as four 32-bit words in host order.
    words = [raw[i : i + 4][::-1] for i in range(0, 16, 4)]
    address = ipaddress.IPv6Address(b"".join(words))
    return str(address.ipv4_mapped or address)


def listeners(pids: list[int]) -> list[Listener]:
    """The listening TCP sockets held by processes pids (read from /proc: their socket
    inodes against their namespaces' tcp tables); processes gone meanwhile are left out."""
    found = []
    for pid in pids:
        try:
            inodes = set()
            for fd in pathlib.Path(f"/proc/{pid}/fd").iterdir():
                try:
                    target = os.readlink(fd)
                except OSError:
                    continue
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
            process = pathlib.Path(f"/proc/{pid}/comm").read_text().strip()
            addresses = None
            for table in ("tcp", "tcp6"):
                path = pathlib.Path(f"/proc/{pid}/net/{table}")
                if not path.exists():
                    continue
                for line in path.read_text().splitlines()[1:]:
                    fields = line.split()
                    if fields[3] != _TCP_LISTEN or fields[9] not in inodes:
                        continue
                    hex_address, hex_port = fields[1].split(":")
                    bound = _address(hex_address)
                    if ipaddress.ip_address(bound).is_unspecified:
                        if addresses is None:
                            addresses = local_addresses(pid)
                        reachable = frozenset(
                            a
                            for a in addresses
                            if table == "tcp6" or ipaddress.ip_address(a).version == 4
                        )
                    else:
                        reachable = frozenset([bound])
                    found.append(Listener(pid, process, bound, int(hex_port, 16), reachable))
        except OSError:  # Gone meanwhile, or not this user's to read.
            continue
    return found


def process_table() -> dict[int, list[str]]:
    """Every process's /proc/<pid>/stat fields after its name (state, parent, process
    group, session, ...), by pid; processes gone meanwhile are left out."""
    table = {}
    for entry in pathlib.Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        table[int(entry.name)] = stat.rsplit(")", 1)[1].split()
    return table


def descendants(pid: int) -> list[int]:
    """pid and every live process below it (by parent links in /proc)."""
    children: dict[int, list[int]] = {}
    for child, fields in process_table().items():
        children.setdefault(int(fields[1]), []).append(child)
    found, todo = [], [pid]
    while todo:
        current = todo.pop()
        found.append(current)
        todo.extend(children.get(current, []))
    return found
