"""Saving and restoring the train state with orbax-checkpoint, safe against kills.

Orbax writes each checkpoint into `<step>.orbax-checkpoint-tmp` and renames it to
`<step>` when complete, so a run killed mid-write leaves the previous checkpoint as
the newest complete one; the trainer's Checkpointer removes such leftovers when it
opens. Old checkpoints are pruned by first renaming them out of the folder, so a kill
mid-delete never leaves a half-deleted step that looks complete.

Each checkpoint records a SHA-256 digest of the state it holds (and the training
loop's counters) in its orbax metadata. Restoring checks the digest; a step that
fails to restore or to match (truncated or garbled files) is reported, moved to
train_dir/checkpoints_corrupt/<step>-<time> by the trainer, and the previous step is
used instead.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import hashlib
import json
import os
import pathlib
import shutil
from collections.abc import Callable
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jaxnerf.errors import TrainingError
from jaxnerf.runs import attempt_fence
from jaxnerf.training.train_step import TrainState

CORRUPT_DIR = "checkpoints_corrupt"
# Old steps are renamed into this folder of the train_dir, then deleted.
_DELETING_DIR = ".checkpoints_deleting"
_TMP_SUFFIX = ocp.path.atomicity.TMP_DIR_SUFFIX
_METADATA_KEY = "jaxnerf"
# Orbax's per-step metadata file, which holds the custom metadata.
_STEP_METADATA_FILE = "_CHECKPOINT_METADATA"


# How long a failed restore waits for its sibling reads before it cancels them.
_PENDING_READS_TIMEOUT_S = 60.0


class _SettlingLoop(asyncio.SelectorEventLoop):
    """An event loop that, when closed, first lets the tasks still pending on it finish.

    Orbax runs a restore's reads as tasks of a fresh loop and closes that loop as soon
    as the gathered result is known. When one read fails (a damaged file), its sibling
    reads are left pending: their TensorStore callbacks later find the loop closed and
    print a traceback each ("Event loop is closed"), and the rest are destroyed at
    interpreter exit with more. Waiting them out here (reads end quickly, damaged or
    not) ends a failed restore with nothing pending.
    """

    def close(self) -> None:
        if not self.is_closed() and not self.is_running():
            pending = [task for task in asyncio.all_tasks(self) if not task.done()]
            if pending:
                self.run_until_complete(_settle(pending, _PENDING_READS_TIMEOUT_S))
        super().close()


async def _settle(tasks: list[asyncio.Task], timeout: float) -> None:
    _, late = await asyncio.wait(tasks, timeout=timeout)
    for task in late:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)  # Retrieves every exception.


class _SettlingPolicy(asyncio.DefaultEventLoopPolicy):
    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        return _SettlingLoop()


@contextlib.contextmanager
def _settling_event_loops():
    """Event loops made inside (by orbax, in any thread) settle their tasks on closing.

    The policy is the process's, so it is in force for one restore only, and the one
    before is put back however the restore ends.
    """
    previous = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(_SettlingPolicy())
    try:
        yield
    finally:
        asyncio.set_event_loop_policy(previous)


def state_digest(state: Any) -> str:
    """SHA-256 over the dtype, shape and bytes of every leaf of a pytree, in order."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(state)):
        array = np.ascontiguousarray(leaf)
        digest.update(f"{array.dtype.str}{array.shape};".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


# The name of the sampler's state on disk: "grid", the name it had when the occupancy
# grid was the only one, so that checkpoints written then still restore.
_SAMPLER_STATE_ON_DISK = "grid"


def _on_disk(state: TrainState) -> dict[str, Any]:
    """The tree a checkpoint holds: the state's fields, the sampler's state only when
    there is one (so the hierarchical sampler's checkpoints keep the layout they had
    before the occupancy grid, and older ones still restore)."""
    tree = {"step": state.step, "params": state.params, "opt_state": state.opt_state}
    if state.sampler_state is not None:
        tree[_SAMPLER_STATE_ON_DISK] = state.sampler_state
    return tree


def _from_disk(tree: dict[str, Any]) -> TrainState:
    fields = dict(tree)
    sampler_state = fields.pop(_SAMPLER_STATE_ON_DISK, None)
    return TrainState(**fields, sampler_state=sampler_state)


def _one_line(error: BaseException, limit: int = 300) -> str:
    text = " ".join(f"{type(error).__name__}: {error}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


class Checkpointer:
    """The checkpoints of one train_dir (under train_dir/checkpoints).

    writer: the trainer's view, which removes unfinished writes on opening and moves
      damaged checkpoints aside; other readers (eval, render) only skip them.
    log: where messages about leftovers and damaged checkpoints go.
    """

    def __init__(
        self,
        train_dir: str | os.PathLike,
        keep: int = 3,
        *,
        writer: bool = False,
        log: Callable[[str], None] = print,
    ):
        self.train_dir = pathlib.Path(train_dir).absolute()
        self.directory = self.train_dir / "checkpoints"
        self.keep = keep
        self.writer = writer
        self._log = log
        if writer:
            if self.directory.exists() and not self.directory.is_dir():
                # Found now rather than at the first save, steps of training later.
                raise NotADirectoryError(f"{self.directory} is a file, not a folder")
            self._remove_unfinished()
        self._manager = self._open()

    def _open(self) -> ocp.CheckpointManager:
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None,  # Pruned here, by rename first (see _prune).
            create=True,
            enable_async_checkpointing=False,
        )
        return ocp.CheckpointManager(self.directory, options=options)

    def _remove_unfinished(self) -> None:
        # Another attempt's write may be under way: a stale one removes nothing.
        attempt_fence.check("the removal of unfinished checkpoint writes")
        if self.directory.is_dir():
            for path in sorted(self.directory.glob(f"*{_TMP_SUFFIX}*")):
                self._log(f"Removing {path}: a checkpoint write that never finished.")
                shutil.rmtree(path, ignore_errors=True)
        shutil.rmtree(self.train_dir / _DELETING_DIR, ignore_errors=True)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def step_path(self, step: int) -> pathlib.Path:
        return self.directory / str(step)

    def save(self, state: TrainState, info: dict[str, Any] | None = None) -> None:
        """Writes the state (once per step) with `info` (JSON values) beside it.

        Raises TrainingError when the write fails (e.g. a full disk); the unfinished
        write is removed and the previous checkpoints stay as they were.
        """
        step = int(state.step)
        if step in self._manager.all_steps():
            return
        attempt_fence.check(f"the checkpoint of step {step}")
        metadata = {_METADATA_KEY: {"digest": state_digest(state), **(info or {})}}
        try:
            self._manager.save(
                step, args=ocp.args.StandardSave(_on_disk(state)), custom_metadata=metadata
            )
            self._manager.wait_until_finished()
        except Exception as e:  # orbax and tensorstore wrap OS errors in several types
            with contextlib.suppress(Exception):  # It may report the same error again.
                self._manager.close()
            self._remove_unfinished()
            self._manager = self._open()
            newest = self.latest_step()
            kept = (
                f"The newest complete checkpoint is still step {newest}."
                if newest is not None
                else "There is no complete checkpoint yet."
            )
            raise TrainingError(
                f"Could not write the checkpoint of step {step} to {self.directory} "
                f"({_one_line(e)}). {kept} Free some disk space (or fix the folder's "
                "permissions) and run the same command again to resume."
            ) from None
        self._prune()

    def _prune(self) -> None:
        if not self.writer:  # Other processes of a multi-process run leave it to the writer.
            self._manager.reload()
            return
        steps = self.all_steps()
        old = steps[: max(0, len(steps) - self.keep)]
        if not old:
            return
        attempt_fence.check("the pruning of old checkpoints")
        deleting = self.train_dir / _DELETING_DIR
        deleting.mkdir(exist_ok=True)
        for step in old:
            path = self.step_path(step)
            if path.is_dir():
                os.replace(path, deleting / path.name)
        shutil.rmtree(deleting, ignore_errors=True)
        self._manager.reload()

    def restore(self, like: TrainState, step: int | None = None) -> TrainState:
        """Restores the newest (or the given) step into the structure of `like`.

        Raises on a damaged checkpoint; restore_newest falls back to older ones.
        """
        step = self.latest_step() if step is None else step
        return self._restore_checked(like, step)[0]

    def _read_info(self, step: int) -> dict[str, Any]:
        # Read here rather than through orbax, which treats an unreadable file as empty
        # (and so would skip the digest check).
        path = self.step_path(step) / _STEP_METADATA_FILE
        try:
            custom = json.loads(path.read_text()).get("custom_metadata") or {}
            return dict(custom.get(_METADATA_KEY, {}))
        except (OSError, ValueError, AttributeError) as e:
            raise ValueError(f"its {path.name} is unreadable ({_one_line(e)})") from None

    def _restore_checked(self, like: TrainState, step: int) -> tuple[TrainState, dict]:
        info = self._read_info(step)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _on_disk(like))
        with _settling_event_loops():
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        state = _from_disk(restored)
        digest = info.pop("digest", None)  # None: written before digests were recorded.
        if digest is not None and digest != state_digest(state):
            raise ValueError("its contents differ from the digest recorded when it was saved")
        if int(state.step) != step:
            raise ValueError(f"it holds step {int(state.step)}")
        return state, info

    def restore_newest(self, like: TrainState) -> tuple[TrainState, dict] | None:
        """The newest checkpoint that restores intact, and the info saved with it.

        Damaged newer steps are reported (and, for the writer, moved aside). Returns
        None when there is no checkpoint; raises TrainingError when none restores.
        """
        failures: list[tuple[int, str]] = []
        for step in reversed(self.all_steps()):
            try:
                state, info = self._restore_checked(like, step)
            except Exception as e:  # Damaged files surface as many error types.
                failures.append((step, _one_line(e)))
                continue
            for bad_step, reason in failures:
                self._report_damaged(bad_step, reason, step)
            if failures and self.writer:
                self._manager.reload()
            return state, info
        if failures:
            listing = "; ".join(f"{self.step_path(s)}: {r}" for s, r in failures)
            raise TrainingError(
                f"No checkpoint in {self.directory} can be restored ({listing}). If the "
                "config or the code changed, use the matching version; otherwise move "
                f"{self.directory} away to train again from step 0."
            )
        return None

    def _report_damaged(self, step: int, reason: str, used: int) -> None:
        path = self.step_path(step)
        if not self.writer:
            self._log(f"Checkpoint {path} is damaged ({reason}); using step {used}.")
            return
        attempt_fence.check(f"the move of damaged checkpoint {path}")
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        aside = self.train_dir / CORRUPT_DIR / f"{step}-{stamp}"
        aside.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, aside)
        self._log(
            f"Checkpoint {path} is damaged ({reason}); moved it to {aside} "
            f"and resuming from step {used} instead."
        )

    def move_all(self, destination: pathlib.Path) -> None:
        """Moves the whole checkpoints folder to `destination` and starts an empty one."""
        attempt_fence.check(f"the move of {self.directory}")
        self._manager.close()
        destination.parent.mkdir(parents=True, exist_ok=True)
        if self.directory.exists():
            os.replace(self.directory, destination)
        self._manager = self._open()

    def close(self) -> None:
        self._manager.close()
