"""How an attempt of a run on Ray went, and whether another attempt may mend it.

The driver (jaxnerf/sweep/ray_backend.py) starts a run again when Ray reports that
its attempt's process or node was lost, and says which; any other error is the run's
failure. Ray's exception types arrive as a module (ray.exceptions), so that this module
needs no Ray to be imported.
"""

from __future__ import annotations

import dataclasses
from typing import Any


class NodeDeclaredDead(Exception):
    """An attempt's node is dead to Ray while its task still looks alive: a node cut off
    or stopped rather than gone, whose task Ray neither fails nor retries."""


@dataclasses.dataclass
class Attempt:
    """How one attempt of a run went: the task's answer, or the error Ray gave instead
    (NodeDeclaredDead where the driver gave the attempt up); its seconds from its start
    on a node; the node id it started on ('' before)."""

    answer: dict[str, Any] | None
    error: BaseException | None
    seconds: float
    node_id: str


def retry_reason(error: BaseException, exceptions: Any, node_alive: bool | None) -> str | None:
    """Why an attempt ended without an answer, where Ray's error says that its process
    or node was lost (another attempt may succeed); None for any other error.

    exceptions: ray.exceptions. node_alive: whether the attempt's node is still in the
    cluster (None: unknown), which tells a lost node from a crashed worker.
    """
    if isinstance(error, NodeDeclaredDead):
        return "its node was lost"
    if isinstance(error, exceptions.OutOfMemoryError):
        return "Ray's memory monitor killed its worker (out of memory)"
    if isinstance(error, exceptions.NodeDiedError | exceptions.LocalRayletDiedError):
        return "its node was lost"
    if isinstance(error, exceptions.WorkerCrashedError):
        if node_alive is False:
            return "its node was lost"
        return "its Ray worker process died (its node lives)"
    return None
