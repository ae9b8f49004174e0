"""jaxnerf/runs/attempt_fence.py: a stale attempt of a run writes nothing; and the
sweep's launcher (jaxnerf/sweep/child.py), which starts each child pinned and tied
to its parent's life."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from jaxnerf.runs import attempt_fence
from jaxnerf.sweep.child import launcher, run_logged

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]

# Each writer of a run folder, tried in a forked child of one process (so that the
# imports are paid once) after another attempt has taken the run over, or not.
_WRITERS = r"""
import json, os, pathlib, sys
import numpy as np
from jaxnerf.config import Config
from jaxnerf.runs import attempt_fence, evaluation, progress_log, run_config, validation_view
from jaxnerf.runs import checkpoints, tensorboard_log
from jaxnerf.training import train_step

state = train_step.init_state(Config(net_depth=1, net_width=4, num_fine_samples=0))

root, taken_over = pathlib.Path(sys.argv[1]), sys.argv[2] == "1"
writers = {
    "metrics.jsonl": lambda run: progress_log.MetricsLog(run / "metrics.jsonl").append({"step": 1}),
    "val/step_000001.png": lambda run: validation_view.write_panel(
        run / "val" / "step_000001.png", np.zeros((2, 2, 3), np.uint8)),
    "metrics.json": lambda run: evaluation._write_atomically(run / "metrics.json", "{}"),
    "config.json": lambda run: run_config.prepare_train_dir(Config(train_dir=str(run))),
    "checkpoints": lambda run: checkpoints.Checkpointer(run, writer=True).save(state),
    "tensorboard": lambda run: tensorboard_log.TensorBoardLog(run / "tensorboard", True).start(0),
}
outcome = {}
for name, write in writers.items():
    run = root / name.replace("/", "_")
    run.mkdir()
    first = attempt_fence.new_attempt(run)
    pid = os.fork()
    if pid == 0:
        attempt_fence.install(run, {attempt_fence.ATTEMPT_VARIABLE: first})
        if taken_over:
            attempt_fence.new_attempt(run)
        write(run)
        os._exit(0)
    _, status = os.waitpid(pid, 0)
    written = sorted(str(p.relative_to(run)) for p in run.rglob("*") if p.is_file())
    outcome[name] = [os.waitstatus_to_exitcode(status), written]
print(json.dumps(outcome))
"""


@pytest.mark.parametrize("taken_over", [False, True])
def test_a_stale_attempt_writes_nothing_into_its_run(tmp_path, taken_over):
    """Every writer of a run folder asks first: once another attempt owns the run, the
    process exits with 75 and the folder holds the attempt record alone; while it is
    current, the same writers write."""
    result = subprocess.run(
        [sys.executable, "-c", _WRITERS, str(tmp_path), "1" if taken_over else "0"],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=240,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    outcome = json.loads(result.stdout.strip().splitlines()[-1])
    for name, (code, written) in outcome.items():
        if taken_over:
            assert code == attempt_fence.STALE_EXIT_CODE, (name, result.stderr)
            assert written == [attempt_fence.ATTEMPT_FILE], (name, written)
        else:
            assert code == 0, (name, result.stderr)
            assert len(written) > 1 and any(w.startswith(name.split("/")[0]) for w in written)
    if taken_over:
        assert result.stderr.count("is stale (the run's current attempt is 2)") == len(outcome)


@pytest.mark.slow
def test_a_trainer_started_as_a_stale_attempt_exits_before_writing(tmp_path):
    """jaxnerf.train with $JAXNERF_RUN_ATTEMPT naming an attempt that is not the run's
    current one: exit 75, one line on stderr, nothing written."""
    run = tmp_path / "run"
    run.mkdir()
    second = [attempt_fence.new_attempt(run) for _ in range(2)][-1]
    attempt_fence.new_attempt(run)
    env = dict(os.environ, JAX_PLATFORMS="cpu", **{attempt_fence.ATTEMPT_VARIABLE: second})
    result = subprocess.run(
        [sys.executable, "-m", "jaxnerf.train", f"--train_dir={run}", "--max_steps=5"],
        capture_output=True, text=True, cwd=REPO_ROOT, env=env, timeout=240,
    )  # fmt: skip
    assert result.returncode == attempt_fence.STALE_EXIT_CODE, result.stdout + result.stderr
    assert "attempt 2 of" in result.stderr and "is stale" in result.stderr
    assert sorted(p.name for p in run.iterdir()) == [attempt_fence.ATTEMPT_FILE]


def test_a_log_is_not_written_by_a_stale_attempt(tmp_path):
    """run_logged asks before each line: once the attempt is stale, the child is
    killed and the log gets nothing more."""
    log = tmp_path / "train.log"
    run = tmp_path
    first = attempt_fence.new_attempt(run)
    script = "import time; [(print('line', i, flush=True), time.sleep(0.05)) for i in range(50)]"
    seen = []

    def may_write() -> bool:
        seen.append(1)
        if len(seen) == 4:
            attempt_fence.new_attempt(run)
        return attempt_fence.is_current(run, first)

    code, _ = run_logged([sys.executable, "-c", script], log, env=dict(os.environ),
                         may_write=may_write)  # fmt: skip
    assert code == attempt_fence.STALE_EXIT_CODE
    lines = log.read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("# "), lines
    assert lines[1:] == ["line 0", "line 1"], lines


def test_the_launcher_pins_the_child_and_ties_it_to_its_parent(tmp_path):
    """The launcher (no preexec_fn: its callers run threads) pins the command to its
    cores and, asked to, arms a parent-death SIGKILL: a parent killed with SIGKILL takes
    its child with it."""
    core = sorted(os.sched_getaffinity(0))[-1]
    affinity = "import os; print(sorted(os.sched_getaffinity(0)))"
    shown = subprocess.run(
        [*launcher([core]), sys.executable, "-c", affinity],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert shown.stdout.strip() == f"[{core}]"
    parent_code = (
        "import subprocess, sys, time\n"
        "from jaxnerf.sweep.child import launcher\n"
        "child = subprocess.Popen([*launcher(die_with_parent=True), 'sleep', '60'])\n"
        "print(child.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE,
                              text=True, cwd=REPO_ROOT, start_new_session=True)  # fmt: skip
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 10
        while b"sleep" not in pathlib.Path(f"/proc/{child}/cmdline").read_bytes():
            assert time.monotonic() < deadline, "the launcher never executed the command"
            time.sleep(0.05)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        while _alive(child):
            assert time.monotonic() < deadline, "the child outlived its parent"
            time.sleep(0.05)
    finally:
        os.killpg(parent.pid, signal.SIGKILL) if parent.poll() is None else None


def _alive(pid: int) -> bool:
    try:
        state = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_attempt_ids_are_new_even_where_the_record_was_lost(tmp_path):
    """A lost or unreadable record starts the numbers again, but never an old id: a
    stale attempt 1 stays stale under a new attempt 1."""
    old = attempt_fence.new_attempt(tmp_path)
    (tmp_path / attempt_fence.ATTEMPT_FILE).unlink()
    assert not attempt_fence.is_current(tmp_path, old)  # No record: nobody is current.
    new = attempt_fence.new_attempt(tmp_path)
    assert new.split(":")[0] == old.split(":")[0] == "1" and new != old
    assert attempt_fence.is_current(tmp_path, new) and not attempt_fence.is_current(tmp_path, old)
    assert attempt_fence.read_attempt(tmp_path) == 1
    assert attempt_fence.new_attempt(tmp_path).startswith("2:")
