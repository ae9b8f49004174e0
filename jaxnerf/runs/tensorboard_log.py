"""train_dir/tensorboard/: a run's TensorBoard event files, written with tensorboardX
(no TensorFlow; the optional extra: pip install -e '.[tensorboard]').

They hold what metrics.jsonl holds (each progress row's values under train/, each
validation render's PSNR under val/), the validation images, and in the subfolder
eval_<split>/ the means of the evaluation at the end of training.

Each attempt of a run (a resume, a restart after a blank render) writes a new event
file in the folder. A killed run may have logged steps past its newest checkpoint,
which the resumed run logs again (or not, when --print_every changed); so that every
reader sees each step once, as metrics.jsonl does (progress_log.MetricsLog.drop_after):

- the resumed run rewrites the earlier files without those events, for every reader
  that opens them afterwards (TensorBoard's data server included, which ignores the
  marks below);
- each file starts with tensorboardX's purge_step mark (a SessionLog.START event at
  the first step it logs), by which a TensorBoard already showing the run drops them
  (its Python loader takes a run's first START for a start, not a restart: hence the
  mark in a fresh run's file too).
"""

from __future__ import annotations

import logging
import os
import pathlib
import struct
import time

import numpy as np

from jaxnerf.errors import ConfigError, TrainingError
from jaxnerf.runs import attempt_fence

FOLDER = "tensorboard"
INSTALL = "pip install -e '.[tensorboard]'"
_EVENT_FILES = "events.out.tfevents.*"
# Where a file is rewritten before it replaces the old: a name TensorBoard does not read
# (it reads every file whose name holds "tfevents").
_REWRITE = "rewriting.tmp"


def require_tensorboardx():
    """The tensorboardX module; a ConfigError saying how to install it when it is missing."""
    try:
        import tensorboardX
    except ImportError:
        raise ConfigError(
            "--tensorboard writes its event files with tensorboardX, which is not installed: "
            f"run {INSTALL} (or pip install tensorboardX), or train without --tensorboard."
        ) from None
    return tensorboardX


class TensorBoardLog:
    """One folder of event files; does nothing when disabled (--tensorboard off, or not
    process 0 of a multi-process run)."""

    def __init__(self, directory: str | os.PathLike, enabled: bool):
        self.directory = pathlib.Path(directory)
        self.enabled = enabled
        self._writer = None
        if enabled:
            require_tensorboardx()

    def start(self, after_step: int) -> None:
        """Opens a new event file for the steps after after_step: removes the later
        events from the folder's earlier files, and marks the new file for TensorBoards
        already reading them (purge_step)."""
        if not self.enabled:
            return
        attempt_fence.check(f"TensorBoard event files in {self.directory}")
        self.close()
        tensorboardx = require_tensorboardx()
        # A NaN is a value here (rays/s of a window with no timed step, a skipped step's
        # loss), written as metrics.jsonl writes it: no warning for each.
        logging.getLogger("tensorboardX.x2num").setLevel(logging.ERROR)
        try:
            if self.directory.is_dir():
                for path in sorted(self.directory.glob(_EVENT_FILES)):
                    _drop_events_after(path, after_step)
            self._writer = tensorboardx.SummaryWriter(
                str(self.directory),
                purge_step=after_step + 1,
                # File names hold the second the writer opened and the host: two writers of
                # one second would share a file (the second truncating it) without this,
                # and readers take a folder's files in name order.
                filename_suffix=f".{time.time_ns():020d}.{os.getpid()}",
            )
        except OSError as e:
            raise TrainingError(
                f"Cannot write TensorBoard event files to {self.directory} ({e}). Free some "
                "disk space (or drop --tensorboard) and run the same command again."
            ) from None

    def scalars(self, step: int, values: dict[str, float], prefix: str) -> None:
        """Writes each value as the scalar <prefix>/<name> at step, to disk at once."""
        if self._writer is None:
            return
        attempt_fence.check("TensorBoard scalars")
        for name, value in values.items():
            self._writer.add_scalar(f"{prefix}/{name}", float(value), step)
        self._writer.flush()

    def image(self, step: int, tag: str, image: np.ndarray) -> None:
        """Writes image, [H, W, 3] uint8, at step, to disk at once."""
        if self._writer is None:
            return
        attempt_fence.check("a TensorBoard image")
        self._writer.add_image(tag, image, step, dataformats="HWC")
        self._writer.flush()

    def move_to(self, destination: pathlib.Path) -> None:
        """Closes the writer and moves the folder (an abandoned attempt's) aside."""
        self.close()
        if self.enabled and self.directory.exists():
            attempt_fence.check(f"the move of {self.directory}")
            destination.parent.mkdir(parents=True, exist_ok=True)
            os.replace(self.directory, destination)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _records(data: bytes) -> list[bytes]:
    """The whole records of a TFRecord file (length, its CRC, payload, its CRC), each as
    written; a record cut short by a kill ends the list."""
    records, start = [], 0
    while start + 12 <= len(data):
        (length,) = struct.unpack("<Q", data[start : start + 8])
        end = start + 12 + length + 4
        if end > len(data):
            break
        records.append(data[start:end])
        start = end
    return records


def _drop_events_after(path: pathlib.Path, step: int) -> None:
    """Rewrites an event file without its events past step (and records cut short or
    garbled by a kill)."""
    from google.protobuf.message import DecodeError
    from tensorboardX.proto.event_pb2 import Event

    def kept(record: bytes) -> bool:
        try:
            return Event.FromString(record[12:-4]).step <= step
        except DecodeError:
            return False

    data = path.read_bytes()
    records = _records(data)
    keep = [record for record in records if kept(record)]
    if len(keep) == len(records) and sum(map(len, records)) == len(data):
        return
    tmp = path.with_name(_REWRITE)
    tmp.write_bytes(b"".join(keep))
    os.replace(tmp, path)


def write_evaluation(train_dir: str | os.PathLike, enabled: bool, result: dict) -> None:
    """The means of an evaluation's metrics.json (psnr, ssim, and lpips when computed) as
    eval_<split>/<name> at its step, in the subfolder eval_<split>/: its own folder, so
    that evaluating the same step again replaces the earlier values (purge_step)."""
    split = result["split"]
    log = TensorBoardLog(pathlib.Path(train_dir) / FOLDER / f"eval_{split}", enabled)
    log.start(after_step=result["step"] - 1)
    try:
        means = {name: result[name] for name in ("psnr", "ssim", "lpips") if name in result}
        log.scalars(result["step"], means, f"eval_{split}")
    finally:
        log.close()
