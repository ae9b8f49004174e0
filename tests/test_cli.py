"""The command-line apps report user errors as one message, exit code 2, no traceback."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from jaxnerf import train as train_lib
from jaxnerf.runs import run_folder
from jaxnerf.scenes import builtin


def _run(module, *args, cwd):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=120,
    )


@pytest.fixture(scope="module")
def broken_scene(tmp_path_factory):
    root = builtin.write_builtin_scene(
        tmp_path_factory.mktemp("cli") / "s", image_size=8, num_train=2, num_val=1, num_test=1
    )
    (root / "transforms_train.json").write_text('{"camera_angle_x": 0.7, "frames": [')
    return root


def _assert_user_error(result, *fragments):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in result.stderr


@pytest.mark.slow
def test_train_reports_missing_data_dir(tmp_path):
    result = _run("jaxnerf.train", f"--data_dir={tmp_path / 'nowhere'}", cwd=tmp_path)
    _assert_user_error(result, "nowhere", "does not exist", "--data_dir")


@pytest.mark.slow
def test_train_reports_malformed_json(tmp_path, broken_scene):
    result = _run(
        "jaxnerf.train", f"--data_dir={broken_scene}", f"--train_dir={tmp_path}/r", cwd=tmp_path
    )
    _assert_user_error(result, "transforms_train.json", "not valid JSON")


@pytest.mark.slow
def test_train_reports_bad_batch_size(tmp_path, broken_scene):
    result = _run("jaxnerf.train", f"--data_dir={broken_scene}", "--batch_size=0", cwd=tmp_path)
    _assert_user_error(result, "--batch_size must be a positive integer")


@pytest.mark.slow
def test_eval_reports_a_folder_that_is_no_run(tmp_path):
    result = _run("jaxnerf.eval", f"--train_dir={tmp_path}", cwd=tmp_path)
    _assert_user_error(result, "config.json", str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps({"seed": 0}))
    result = _run("jaxnerf.eval", f"--train_dir={tmp_path}", cwd=tmp_path)
    _assert_user_error(result, "no checkpoint")


def test_every_app_refuses_words_that_are_not_flags(capsys):
    from jaxnerf.errors import run_main

    called = []
    with pytest.raises(SystemExit) as stopped:
        run_main(called.append, ["jaxnerf.eval", "runs/lego"])
    assert stopped.value.code == 2 and not called
    err = capsys.readouterr().err
    assert "Unexpected arguments ['runs/lego']; flags look like --name=value." in err


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_outside_training_exits_130_without_a_traceback(capsys, signum):
    from jaxnerf.errors import run_main

    def signalled(argv):
        # To this thread: a signal sent to the process may land on one of jax's threads,
        # and then the main thread sleeps on, unwoken, and runs the handler only later.
        signal.raise_signal(signum)
        for _ in range(100):  # Python runs the handler between bytecodes: within a turn.
            time.sleep(0.1)
        raise AssertionError("the signal did not stop the app")

    handler_before = signal.getsignal(signal.SIGTERM)
    # Python turns SIGINT into KeyboardInterrupt only where it was not ignored at start
    # and no library has replaced its handler since: the test starts from Python's own.
    interrupt_before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(SystemExit) as stopped:
            run_main(signalled, ["jaxnerf.eval"])
    finally:
        signal.signal(signal.SIGINT, interrupt_before)
    assert stopped.value.code == 130
    name = signal.Signals(signum).name
    expected = f"jaxnerf: stopped by {name}; files written so far are kept.\n"
    assert capsys.readouterr().err == expected
    assert signal.getsignal(signal.SIGTERM) is handler_before


@pytest.mark.slow
def test_train_dir_alone_resumes_a_run_with_its_own_config(tiny_config, tmp_path):
    """A run trained from settings far from the demo preset, stopped at step 3, resumed
    by `jaxnerf.train --train_dir=DIR` alone: no preset beneath, the run's own config,
    and the final weights of an uninterrupted run, bit for bit."""
    scene = builtin.write_builtin_scene(
        tmp_path / "s", image_size=8, num_train=2, num_val=1, num_test=1
    )
    config = dataclasses.replace(
        tiny_config, data_dir=str(scene), max_steps=6, checkpoint_every=3, print_every=1,
        train_dir=str(tmp_path / "resumed"),
    )  # fmt: skip
    train_lib.train(config, until_step=3)
    result = _run("jaxnerf.train", f"--train_dir={config.train_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "with its own config.json" in result.stdout and "demo preset" not in result.stdout
    assert "Resumed from" in result.stdout and "new values" not in result.stdout
    straight = train_lib.train(dataclasses.replace(config, train_dir=str(tmp_path / "straight")))
    saved_config, resumed = run_folder.restore_run(config.train_dir)
    assert saved_config == config and int(resumed.step) == 6
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(straight.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # A flag given beside it still overrides, and one that changes the run is refused.
    refused = _run(
        "jaxnerf.train", f"--train_dir={config.train_dir}", "--net_width=32", cwd=tmp_path
    )
    _assert_user_error(refused, "net_width")
