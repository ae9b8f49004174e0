"""Saving and restoring the train state with orbax-checkpoint.

Orbax writes each checkpoint into a temporary folder and renames it when complete,
so a run killed mid-write leaves the previous checkpoint as the newest valid one.
"""

from __future__ import annotations

import os
import pathlib

import jax
import orbax.checkpoint as ocp

from jaxnerf.training import TrainState


class Checkpointer:
    """The checkpoints of one train_dir (under train_dir/checkpoints)."""

    def __init__(self, train_dir: str | os.PathLike, keep: int = 3):
        self.directory = pathlib.Path(train_dir).absolute() / "checkpoints"
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=False
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, state: TrainState) -> None:
        step = int(state.step)
        if step in self._manager.all_steps():
            return
        self._manager.save(step, args=ocp.args.StandardSave(state))
        self._manager.wait_until_finished()

    def restore(self, like: TrainState, step: int | None = None) -> TrainState:
        """Restores the newest (or the given) step into the structure of `like`."""
        step = self.latest_step() if step is None else step
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        return self._manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def close(self) -> None:
        self._manager.close()
