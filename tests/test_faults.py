"""Faults: kills at any moment, damaged checkpoints, full disks, NaNs, blank renders."""

import dataclasses
import json
import os
import pathlib
import queue
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from jaxnerf import train as train_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, TrainingError
from jaxnerf.runs import checkpoints, guards, run_config, run_folder
from jaxnerf.scenes import builtin, datasets
from jaxnerf.training import train_step
from tests.conftest import device_rays, leaves_equal

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return builtin.write_builtin_scene(
        root / "s", image_size=16, num_train=4, num_val=1, num_test=1
    )


@pytest.fixture(scope="module")
def cfg(tiny_config, tiny_scene):
    # One max_steps for all tests, which stop early with until_step: they share one
    # compiled train step.
    return dataclasses.replace(
        tiny_config, data_dir=str(tiny_scene), max_steps=150, print_every=10, checkpoint_every=2
    )


def _restore_final(train_dir, config):
    checkpointer = checkpoints.Checkpointer(train_dir)
    try:
        return checkpointer.restore(train_step.init_state(config))
    finally:
        checkpointer.close()


def _steps_logged(train_dir):
    lines = (pathlib.Path(train_dir) / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["step"] for line in lines if "event" not in json.loads(line)]


# ---------------------------------------------------------------------------------------
# Kills of a real training process.


class _Trainer:
    """`python -m jaxnerf.train --flagfile=...` in a subprocess, its output read live.

    faults: flags of tests/trainer_with_faults.py, which then runs the trainer instead.
    """

    def __init__(self, flagfile, cwd, separate_stderr=False, faults=(), **env):
        full_env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1", **env)
        self._stderr_file = tempfile.TemporaryFile("w+") if separate_stderr else None
        full_env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])
        module = "tests.trainer_with_faults" if faults else "jaxnerf.train"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", module, f"--flagfile={flagfile}", *faults],
            stdout=subprocess.PIPE,
            stderr=self._stderr_file or subprocess.STDOUT,
            text=True,
            cwd=cwd,
            env=full_env,
        )
        self.stderr = ""  # With separate_stderr, read by finish().
        self.lines: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self._queue.put(line)
        self._queue.put(None)

    @property
    def output(self):
        return "".join(self.lines)

    def wait_for(self, condition, timeout=90):
        """Reads output until condition() holds (checked after every line and 20 times
        a second); fails with the output on a timeout or an early exit."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                pytest.fail(f"timed out waiting; output so far:\n{self.output}")
            try:
                line = self._queue.get(timeout=0.05)
            except queue.Empty:
                continue
            if line is None:
                pytest.fail(f"the trainer exited early:\n{self.output}")
            self.lines.append(line)

    def wait_for_line(self, fragment, timeout=90):
        self.wait_for(lambda: any(fragment in line for line in self.lines), timeout)

    def finish(self, timeout=90):
        try:
            self.proc.wait(timeout=timeout)
        finally:
            self.proc.kill()
            self._reader.join(timeout=10)
        while not self._queue.empty():
            line = self._queue.get()
            if line is not None:
                self.lines.append(line)
        if self._stderr_file is not None:
            self._stderr_file.seek(0)
            self.stderr = self._stderr_file.read()
        return self.proc.returncode


@pytest.fixture
def start_trainer():
    started = []

    def start(*args, **env):
        trainer = _Trainer(*args, **env)
        started.append(trainer)
        return trainer

    yield start
    for trainer in started:
        if trainer.proc.poll() is None:
            trainer.proc.kill()
        trainer.proc.wait(timeout=30)


def _write_flagfile(path, config):
    lines = []
    for name, value in dataclasses.asdict(config).items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        lines.append(f"--{name}={text}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
def test_killed_anywhere_resumes_to_the_uninterrupted_result(cfg, tmp_path, start_trainer):
    run_cfg = dataclasses.replace(cfg, checkpoint_every=50, print_every=25, keep_checkpoints=2)
    reference = train_lib.train(dataclasses.replace(run_cfg, train_dir=str(tmp_path / "ref")))

    run_dir = tmp_path / "run"
    flagfile = _write_flagfile(
        tmp_path / "run.flags", dataclasses.replace(run_cfg, train_dir=str(run_dir))
    )
    ckpt_dir = run_dir / "checkpoints"

    # 1. SIGKILL while the checkpoint of step 100 is being written (its commit is held
    #    back): step 50 stays the newest complete checkpoint.
    hold = ("--hold_commit_seconds=60", "--hold_commit_from_step=100")
    first = start_trainer(flagfile, tmp_path, faults=hold)
    first.wait_for(lambda: any(ckpt_dir.glob("100.orbax-checkpoint-tmp*")))
    first.proc.send_signal(signal.SIGKILL)
    assert first.finish() == -signal.SIGKILL
    assert (ckpt_dir / "50").is_dir() and not (ckpt_dir / "100").exists()

    # 2. Run to the end: the unfinished write is cleared away, training resumes from
    #    step 50, and the result is the uninterrupted run's, bit for bit. (A kill
    #    between checkpoint writes: test_occupancy_runs' kill test, the same code path.)
    last = start_trainer(flagfile, tmp_path)
    assert last.finish() == 0, last.output
    assert "a checkpoint write that never finished" in last.output
    assert f"Resumed from {ckpt_dir / '50'}" in last.output
    assert not list(ckpt_dir.glob("*orbax-checkpoint-tmp*"))
    final = _restore_final(run_dir, run_cfg)
    assert int(final.step) == 150
    assert leaves_equal(final.params, reference.params)
    assert leaves_equal(final.opt_state, reference.opt_state)
    # The log reads as one run's: rows a killed process wrote past its checkpoint went.
    assert _steps_logged(run_dir) == list(range(25, 151, 25))


@pytest.mark.slow
def test_sigterm_saves_the_current_step_and_exits_130(cfg, tmp_path, capsys, monkeypatch):
    real_step = train_step.train_step

    def signal_at_step_5(state, *args):
        if int(state.step) == 5:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_step(state, *args)

    monkeypatch.setattr(train_lib.train_step, "train_step", signal_at_step_5)
    run_cfg = dataclasses.replace(cfg, checkpoint_every=100, train_dir=str(tmp_path))
    handler_before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as exited:
        train_lib.train(run_cfg)
    assert exited.value.code == 130
    assert (
        "SIGTERM: saved a checkpoint; the newest checkpoint is step 6. Resume with the same "
        f"command (--train_dir={tmp_path})." in capsys.readouterr().out
    )
    assert checkpoints.Checkpointer(tmp_path).all_steps() == [6]
    assert signal.getsignal(signal.SIGTERM) is handler_before  # Handlers are put back...
    assert signal.set_wakeup_fd(-1) == -1  # ...and so is the wakeup fd.


@pytest.mark.slow
def test_a_signal_during_the_last_step_stops_before_anything_after_training(
    cfg, tmp_path, capsys, monkeypatch
):
    # The last step's checkpoint is the final one; what would follow training (the
    # evaluation of --eval_at_end) must not start after the request to stop.
    real_step = train_step.train_step
    last = 4

    def signal_in_the_last_step(state, *args):
        if int(state.step) == last - 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return real_step(state, *args)

    monkeypatch.setattr(train_lib.train_step, "train_step", signal_in_the_last_step)
    run_cfg = dataclasses.replace(cfg, max_steps=last, train_dir=str(tmp_path))
    with pytest.raises(SystemExit) as exited:
        train_lib.train(run_cfg)
    assert exited.value.code == 130
    assert (
        f"SIGTERM: nothing new to save; the newest checkpoint is step {last}."
        in capsys.readouterr().out
    )
    assert checkpoints.Checkpointer(tmp_path).all_steps()[-1] == last


@pytest.mark.slow
def test_signal_while_nothing_is_unsaved_exits_at_once(cfg, tmp_path, start_trainer):
    run_dir = tmp_path / "run"
    flagfile = _write_flagfile(
        tmp_path / "run.flags", dataclasses.replace(cfg, train_dir=str(run_dir))
    )
    trainer = start_trainer(flagfile, tmp_path)
    trainer.wait_for_line("Training on")  # Before the first step is compiled.
    trainer.proc.send_signal(signal.SIGINT)
    assert trainer.finish(timeout=30) == 130
    assert "SIGINT: nothing new to save; there is no checkpoint yet" in trainer.output
    assert "Compiled" not in trainer.output


@pytest.mark.slow
def test_signal_while_native_code_holds_the_main_thread_exits_soon(cfg, tmp_path, start_trainer):
    # Python cannot run the handler until the native code returns (an XLA compilation
    # can take a minute): the watcher thread exits instead, the run holding nothing new.
    run_dir = tmp_path / "run"
    flagfile = _write_flagfile(
        tmp_path / "run.flags", dataclasses.replace(cfg, train_dir=str(run_dir))
    )
    trainer = start_trainer(flagfile, tmp_path, faults=("--stall_restore_seconds=120",))
    trainer.wait_for_line("Stalling in native code")
    trainer.proc.send_signal(signal.SIGTERM)
    assert trainer.finish(timeout=30) == 130
    assert "SIGTERM: nothing new to save; there is no checkpoint yet" in trainer.output


@pytest.mark.slow
def test_a_second_signal_while_saving_exits_at_once_without_saving(cfg, tmp_path, start_trainer):
    run_dir = tmp_path / "run"
    flagfile = _write_flagfile(
        tmp_path / "run.flags", dataclasses.replace(cfg, train_dir=str(run_dir))
    )
    hold = ("--hold_commit_seconds=120", "--hold_commit_from_step=2")
    trainer = start_trainer(flagfile, tmp_path, faults=hold)
    ckpt_dir = run_dir / "checkpoints"
    trainer.wait_for(lambda: any(ckpt_dir.glob("2.orbax-checkpoint-tmp*")))
    trainer.proc.send_signal(signal.SIGTERM)  # Left to the loop, after the save...
    time.sleep(1)  # (Sent together, the two would merge into one pending signal.)
    trainer.proc.send_signal(signal.SIGTERM)  # ...which the user will not wait for.
    assert trainer.finish(timeout=30) == 130
    assert "SIGTERM: stopped without saving; there is no checkpoint yet" in trainer.output
    assert not (ckpt_dir / "2").exists()


def _record_closes(monkeypatch, closed, on_closing_tensorboard=lambda: None):
    """Appends "tensorboard" and "checkpointer" to `closed` as the run's cleanup closes
    them; calls on_closing_tensorboard() first thing."""
    board_cls = train_lib.tensorboard_log.TensorBoardLog
    close_board, close_checkpointer = board_cls.close, checkpoints.Checkpointer.close

    def recorded_close_board(self):
        on_closing_tensorboard()
        close_board(self)
        closed.append("tensorboard")

    def recorded_close_checkpointer(self):
        close_checkpointer(self)
        closed.append("checkpointer")

    monkeypatch.setattr(board_cls, "close", recorded_close_board)
    monkeypatch.setattr(checkpoints.Checkpointer, "close", recorded_close_checkpointer)


def test_signal_while_nothing_is_unsaved_still_cleans_up(cfg, tmp_path, capsys, monkeypatch):
    real_restore = checkpoints.Checkpointer.restore_newest

    def signal_before_restoring(self, like):
        os.kill(os.getpid(), signal.SIGTERM)
        return real_restore(self, like)

    monkeypatch.setattr(checkpoints.Checkpointer, "restore_newest", signal_before_restoring)
    closed = []
    _record_closes(monkeypatch, closed)
    handler_before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as exited:
        train_lib.train(dataclasses.replace(cfg, train_dir=str(tmp_path)))
    assert exited.value.code == 130
    assert "SIGTERM: nothing new to save; there is no checkpoint yet" in capsys.readouterr().out
    assert closed == ["tensorboard", "checkpointer"]
    assert signal.getsignal(signal.SIGTERM) is handler_before


def test_signal_during_the_cleanup_lets_it_finish_then_exits_130(
    cfg, tmp_path, capsys, monkeypatch
):
    def sigterm():
        os.kill(os.getpid(), signal.SIGTERM)

    closed = []
    _record_closes(monkeypatch, closed, on_closing_tensorboard=sigterm)
    with pytest.raises(SystemExit) as exited:
        train_lib.train(dataclasses.replace(cfg, train_dir=str(tmp_path)), until_step=2)
    assert exited.value.code == 130
    assert closed == ["tensorboard", "checkpointer"]
    assert "SIGTERM: nothing new to save; the newest checkpoint is step 2" in (
        capsys.readouterr().out
    )


# ---------------------------------------------------------------------------------------
# Damaged checkpoints.


def _truncate_every_file(step_dir):
    for path in step_dir.rglob("*"):
        if path.is_file():
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _garble_metadata(step_dir):
    path = step_dir / "_CHECKPOINT_METADATA"
    data = bytearray(path.read_bytes())
    data[len(data) // 2 :] = bytes(255 - b for b in data[len(data) // 2 :])
    path.write_bytes(bytes(data))


def _swap_in_other_contents(step_dir):
    # Well-formed files of another state: only the digest can tell.
    other = step_dir.parent / "4"
    for item in other.iterdir():
        if item.is_dir():
            shutil.rmtree(step_dir / item.name)
            shutil.copytree(item, step_dir / item.name)


@pytest.mark.slow
@pytest.mark.parametrize(
    "damage, reason",
    [
        (_truncate_every_file, ""),
        (_garble_metadata, "_CHECKPOINT_METADATA is unreadable"),
        (_swap_in_other_contents, "differ from the digest"),
    ],
    ids=["truncated", "garbled-metadata", "other-contents"],
)
def test_damaged_newest_checkpoint_is_set_aside(cfg, tmp_path, capsys, damage, reason):
    run_cfg = dataclasses.replace(cfg, train_dir=str(tmp_path))
    straight = train_lib.train(run_cfg, until_step=6)
    newest = tmp_path / "checkpoints" / "6"
    damage(newest)
    capsys.readouterr()

    # Readers skip it, and leave it where it is.
    _, state = run_folder.restore_run(str(tmp_path))
    assert int(state.step) == 4 and newest.is_dir()
    out = capsys.readouterr().out
    assert f"Checkpoint {newest} is damaged" in out and reason in out

    # The trainer moves it aside, resumes from step 4 and trains steps 5 and 6 again.
    resumed = train_lib.train(run_cfg, until_step=6)
    out = capsys.readouterr().out
    assert f"Checkpoint {newest} is damaged" in out and "resuming from step 4" in out
    (aside,) = (tmp_path / "checkpoints_corrupt").iterdir()
    assert aside.name.startswith("6-") and str(aside) in out
    assert leaves_equal(resumed.params, straight.params)
    assert checkpoints.Checkpointer(tmp_path).all_steps() == [2, 4, 6]


def _cut_to_100_bytes(paths):
    for path in paths:
        path.write_bytes(path.read_bytes()[:100])


# Each kind of file of a step, as orbax lays it out.
_FILE_KINDS = {
    "data": lambda step: [p for p in (step / "default").rglob("d/*") if p.stat().st_size > 1024],
    "manifest": lambda step: list(step.rglob("manifest.ocdbt")),
    "metadata": lambda step: [step / "default" / "_METADATA", *step.rglob("array_metadatas/*")],
    "sharding": lambda step: [step / "default" / "_sharding"],
}


@pytest.mark.slow
def test_recovering_from_damage_to_each_kind_of_file_ends_cleanly(cfg, tmp_path, start_trainer):
    # A failed restore used to leave orbax's sibling reads pending, and the run printed
    # hundreds of "Event loop is closed" tracebacks after recovering.
    run_cfg = dataclasses.replace(
        cfg, train_dir=str(tmp_path / "run"), max_steps=12, keep_checkpoints=6
    )
    train_lib.train(run_cfg, until_step=10)
    ckpt_dir = tmp_path / "run" / "checkpoints"
    damaged = dict(zip(_FILE_KINDS, (10, 8, 6, 4), strict=True))
    for kind, step in damaged.items():
        files = _FILE_KINDS[kind](ckpt_dir / str(step))
        assert files and all(p.is_file() for p in files), kind
        _cut_to_100_bytes(files)
    flagfile = _write_flagfile(tmp_path / "run.flags", run_cfg)
    trainer = start_trainer(flagfile, tmp_path, separate_stderr=True)
    assert trainer.finish() == 0, trainer.output + trainer.stderr
    assert "Traceback" not in trainer.stderr and "Exception ignored" not in trainer.stderr
    assert trainer.stderr.strip() == "", trainer.stderr
    for step in (10, 8, 6):  # The step's contents are unreadable: set aside.
        assert f"Checkpoint {ckpt_dir / str(step)} is damaged" in trainer.output
    # A damaged _sharding is only a hint for restoring: the digest decides.
    resumed = re.search(r"Resumed from .*/checkpoints/(\d+)", trainer.output)
    assert resumed and int(resumed.group(1)) in (2, 4), trainer.output
    assert int(_restore_final(tmp_path / "run", run_cfg).step) == 12


def test_no_restorable_checkpoint_is_an_error(cfg, tmp_path):
    run_cfg = dataclasses.replace(cfg, train_dir=str(tmp_path))
    train_lib.train(run_cfg, until_step=2)
    _truncate_every_file(tmp_path / "checkpoints" / "2")
    with pytest.raises(TrainingError, match="No checkpoint in .* can be restored"):
        train_lib.train(run_cfg, until_step=2)
    assert (tmp_path / "checkpoints" / "2").is_dir()  # Nothing moved: maybe not damage.


# Orbax's writer threads report the failed write once more while shutting down.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_full_disk_during_a_write_keeps_the_previous_checkpoint(cfg, tmp_path):
    state = train_step.init_state(cfg)
    messages = []  # Not printed: pytest's capture file is under the size limit too.
    checkpointer = checkpoints.Checkpointer(tmp_path, writer=True, log=messages.append)
    checkpointer.save(state.replace(step=state.step + 2))
    # A file-size limit makes writes fail as a full disk does (EFBIG instead of ENOSPC).
    old_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (256, old_limit[1]))
    try:
        with pytest.raises(TrainingError, match="newest complete checkpoint is still step 2"):
            checkpointer.save(state.replace(step=state.step + 4))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_limit)
        signal.signal(signal.SIGXFSZ, old_handler)
    assert checkpointer.all_steps() == [2]
    assert sorted(p.name for p in checkpointer.directory.iterdir()) == ["2"]
    restored, _ = checkpointer.restore_newest(state)
    assert int(restored.step) == 2 and leaves_equal(restored.params, state.params)
    checkpointer.close()


def test_train_dir_that_cannot_be_made_is_a_clear_error(cfg, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match=f"Cannot create --train_dir {blocker / 'run'}"):
        train_lib.train(dataclasses.replace(cfg, train_dir=str(blocker / "run")))


def _read_only_folder(run):
    if os.name != "posix" or os.geteuid() == 0:
        pytest.skip("root may write to a read-only folder")
    run.mkdir()
    run.chmod(0o500)


def _folder_where_the_config_goes(run):
    (run / "config.json.tmp").mkdir(parents=True)  # Config.save writes this, then renames.


def _file_where_the_checkpoints_go(run):
    run.mkdir()
    (run / "checkpoints").write_text("")


@pytest.mark.parametrize(
    "block, message",
    [
        (_read_only_folder, "Cannot write to --train_dir"),
        (_folder_where_the_config_goes, "Cannot write to --train_dir"),
        (_file_where_the_checkpoints_go, "Cannot write checkpoints under --train_dir"),
    ],
    ids=["read-only", "config-blocked", "checkpoints-blocked"],
)
def test_unwritable_train_dir_is_a_clear_error(cfg, tmp_path, block, message):
    run = tmp_path / "run"
    block(run)
    try:
        with pytest.raises(ConfigError, match=f"{message} {run}"):
            train_lib.train(dataclasses.replace(cfg, train_dir=str(run)))
    finally:
        run.chmod(0o700)


# ---------------------------------------------------------------------------------------
# Resuming with another config.


def _saved(tmp_path, config):
    path = tmp_path / "config.json"
    config.save(path)
    return path


def test_resume_config_changes_need_permission(cfg, tmp_path):
    path = _saved(tmp_path, dataclasses.replace(cfg, train_dir=str(tmp_path)))
    same = dataclasses.replace(
        cfg,
        # Another spelling of the same folders is no change.
        data_dir=os.path.relpath(cfg.data_dir) + os.sep,
        train_dir=str(tmp_path / "moved"),
    )
    assert run_config.check_resume_config(same, path) == []
    # Process 1 of a multi-process run reads the config.json that process 0 wrote.
    other_process = dataclasses.replace(
        cfg, coordinator_address="127.0.0.1:1234", num_processes=2, process_id=1
    )
    assert run_config.check_resume_config(other_process, path) == []
    safe = dataclasses.replace(cfg, max_steps=7, print_every=3)
    with pytest.raises(ConfigError, match="max_steps .*print_every.*--allow_config_change"):
        run_config.check_resume_config(safe, path)
    allowed = dataclasses.replace(safe, allow_config_change=True)
    assert run_config.check_resume_config(allowed, path) == ["max_steps", "print_every"]
    unsafe = dataclasses.replace(allowed, net_width=8, lr_init=1e-3)
    with pytest.raises(ConfigError, match="net_width .*lr_init") as error:
        run_config.check_resume_config(unsafe, path)
    assert "max_steps" not in str(error.value)


# ---------------------------------------------------------------------------------------
# Non-finite steps.


@pytest.mark.slow
def test_one_nan_step_is_skipped_and_logged(cfg, tmp_path, monkeypatch):
    real_step = train_step.train_step
    poisoned_step = 3

    def nan_at_one_step(state, all_rays, all_pixels, config, layout=None, ray_subset=None):
        if int(state.step) == poisoned_step:
            all_pixels = all_pixels * np.float32(np.nan)
        return real_step(state, all_rays, all_pixels, config, layout, ray_subset)

    monkeypatch.setattr(train_lib.train_step, "train_step", nan_at_one_step)
    run_cfg = dataclasses.replace(cfg, train_dir=str(tmp_path))
    state = train_lib.train(run_cfg, until_step=6)
    monkeypatch.undo()

    # The reference applies every step but the poisoned one, which only counts.
    split = datasets.load_split(run_cfg, "train")
    all_rays, all_pixels = device_rays(*datasets.split_rays(split, run_cfg))
    expected = train_step.init_state(run_cfg)
    for k in range(6):
        if k == poisoned_step:
            expected = expected.replace(step=expected.step + 1)
        else:
            expected, _ = train_step.train_step(
                expected, all_rays, all_pixels, run_cfg.for_compile(), None
            )
    assert int(state.step) == 6
    assert leaves_equal(state.params, expected.params)
    assert leaves_equal(state.opt_state, expected.opt_state)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    events = [r for r in rows if r.get("event") == "nonfinite_step_skipped"]
    assert [(r["step"], r["in_a_row"]) for r in events] == [(poisoned_step + 1, 1)]
    assert np.isnan(events[0]["loss"])


# ---------------------------------------------------------------------------------------
# Centre crop warm-up and blank renders.


def test_central_ray_indices_match_a_mask():
    num_images, height, width = 2, 8, 6
    index = train_step.central_ray_indices(num_images, height, width, 0.5)
    mask = np.zeros((num_images, height, width), bool)
    mask[:, 2:6, 2:4] = True  # dh = floor(4 * 0.5) = 2 rows, dw = floor(3 * 0.5) = 1.
    np.testing.assert_array_equal(index, np.flatnonzero(mask))
    assert train_step.central_ray_indices(1, 8, 8, 1.0).size == 64


@pytest.mark.slow
def test_precrop_steps_draw_only_central_rays(cfg, tmp_path, monkeypatch):
    split = datasets.load_split(cfg, "train")
    rays, pixels = datasets.split_rays(split, cfg)
    central = train_step.central_ray_indices(len(split.names), split.height, split.width, 0.5)
    # Pixels outside the centre are NaN: a step drawing any of them is non-finite.
    poisoned = np.full_like(pixels, np.nan)
    poisoned[central] = pixels[central]
    monkeypatch.setattr(datasets, "split_rays", lambda split, config: (rays, poisoned))
    run_cfg = dataclasses.replace(
        cfg, precrop_steps=3, max_nonfinite_steps=5, train_dir=str(tmp_path)
    )
    train_lib.train(run_cfg, until_step=6)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    skipped = [r["step"] for r in rows if r.get("event") == "nonfinite_step_skipped"]
    assert skipped == [4, 5, 6]  # Steps 1-3 saw only the centre; 4 to 6 every ray.


def test_blank_means_all_transparent_or_on_blender_scenes_all_opaque():
    blender, llff = Config(dataset="blender"), Config(dataset="llff")
    assert guards.is_blank(0.0, 0.005, blender) and guards.is_blank(0.0, 0.005, llff)
    assert guards.is_blank(0.995, 1.0, blender)
    assert not guards.is_blank(0.995, 1.0, llff)  # Forward-facing scenes fill the frame.
    assert not guards.is_blank(0.0, 1.0, blender) and not guards.is_blank(0.0, 0.02, llff)


def _white_scene_config(cfg, train_dir, **changes):
    # A high rate empties the tiny network's space within three steps, from most seeds
    # (seeds 0 and 2-5 at step 2; seed 1 settles on white colour at partial opacity,
    # which fits white pixels as well: the test starts from seed 2, whose restart, 3,
    # collapses too).
    values = dict(
        train_dir=str(train_dir),
        seed=2,
        max_steps=6,
        lr_init=0.2,
        lr_final=0.2,
        blank_check_steps=6,
        blank_patience=2,
    )
    return dataclasses.replace(cfg, **{**values, **changes})


@pytest.fixture
def white_images(monkeypatch):
    """Every training pixel white: the best render is empty space, a blank render."""
    real_split_rays = datasets.split_rays

    def white(split, config):
        rays, pixels = real_split_rays(split, config)
        return rays, np.ones_like(pixels)

    monkeypatch.setattr(datasets, "split_rays", white)


@pytest.mark.slow
def test_blank_render_restart_equals_a_run_with_the_next_seed(cfg, tmp_path, capsys, white_images):
    restarted = train_lib.train(_white_scene_config(cfg, tmp_path / "a", blank_restarts=1))
    out = capsys.readouterr().out
    assert out.count("Restarting from step 0 with seed 3") == 1 and "--seed=3" in out
    # Seed 3 collapses too; with no restart left, that is a warning.
    assert out.count("Warning: the render has been blank") == 1, out
    (aside,) = (tmp_path / "a").glob("blank_seed2-*")
    assert (aside / "checkpoints").is_dir()
    events = [json.loads(line) for line in (aside / "metrics.jsonl").read_text().splitlines()]
    assert [(e["event"], e["seed"]) for e in events if "event" in e] == [("blank_render", 2)]
    direct = train_lib.train(_white_scene_config(cfg, tmp_path / "b", seed=3))
    assert int(restarted.step) == int(direct.step) == 6
    assert leaves_equal(restarted.params, direct.params)
    # Resuming the restarted run keeps its seed: nothing left to train, same state.
    again = train_lib.train(_white_scene_config(cfg, tmp_path / "a", blank_restarts=1))
    assert "seed 3" in capsys.readouterr().out
    assert leaves_equal(again.params, direct.params)


def test_config_validates_new_fields():
    with pytest.raises(ConfigError, match="--precrop_fraction"):
        Config(precrop_fraction=0.0).validate()
    with pytest.raises(ConfigError, match="--blank_patience"):
        Config(blank_patience=0).validate()
