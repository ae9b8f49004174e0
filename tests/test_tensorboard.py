"""--tensorboard and --val_every: the event files read back with TensorBoard's own readers
equal metrics.jsonl, also across a kill and resume; the validation panels are the
render of the view; a missing tensorboardX is a clear error before anything is written."""

import dataclasses
import json
import pathlib
import shutil
import sys

import imageio.v3 as iio
import jax
import numpy as np
import pytest
from tensorboard.backend.event_processing import (
    event_accumulator,
    event_file_loader,
    plugin_event_accumulator,
)
from tensorboard.util import tensor_util

from jaxnerf import devices
from jaxnerf import train as train_lib
from jaxnerf.errors import ConfigError
from jaxnerf.export.images import to_uint8
from jaxnerf.metrics import image_quality
from jaxnerf.nerf import model
from jaxnerf.runs import evaluation, tensorboard_log
from jaxnerf.scenes import datasets

# checkpoint_every 4; the killed attempt (print_every 2) stops after step 7 (reported: the
# last step of an attempt is), its checkpoint of step 7 lost; the resumed one (print_every
# 4) goes to 8, so that the killed attempt's rows of steps 6 and 7 are not logged again.
KILLED_AT, LAST_STEP = 7, 8


def _events(directory):
    """TensorBoard's classic reader over a folder of event files, every event kept."""
    reader = event_accumulator.EventAccumulator(
        str(directory), size_guidance={event_accumulator.SCALARS: 0, event_accumulator.IMAGES: 0}
    )
    reader.Reload()
    return reader


def _server_reader(directory):
    """The reader the TensorBoard server loads a run with (--load_fast=false)."""
    reader = plugin_event_accumulator.EventAccumulator(
        str(directory), size_guidance={plugin_event_accumulator.TENSORS: 0}
    )
    reader.Reload()
    return reader


def _scalars_of(classic, server):
    """{tag: [(step, value)]} by each reader, after reading what is new."""
    classic.Reload()
    server.Reload()
    by_classic = {
        tag: [(e.step, e.value) for e in classic.Scalars(tag)] for tag in classic.Tags()["scalars"]
    }
    by_server = {
        tag: [
            (e.step, tensor_util.make_ndarray(e.tensor_proto).item()) for e in server.Tensors(tag)
        ]
        for tag in server.Tags()["tensors"]
        if not tag.endswith("truth_render_depth")
    }
    return by_classic, by_server


def _scalars_as_read(directory, live=()):
    """{reader: {tag: [(step, value)]}}: by the classic reader and the server's, each
    opened now, by the raw records of every file (what the server's data server,
    --load_fast=true, reads: it does not purge), and by live readers (classic, server)
    that read the folder before."""
    by_reader = {}
    by_reader["classic"], by_reader["server"] = _scalars_of(
        _events(directory), _server_reader(directory)
    )
    if live:
        by_reader["live classic"], by_reader["live server"] = _scalars_of(*live)
    raw = {}
    for path in sorted(directory.glob("events.out.tfevents.*")):
        for event in event_file_loader.LegacyEventFileLoader(str(path)).Load():
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    raw.setdefault(value.tag, []).append((event.step, value.simple_value))
    by_reader["raw"] = raw
    return by_reader


def _rows(train_dir):
    return [json.loads(line) for line in (train_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def resumed_run(tiny_run, tmp_path_factory):
    """(config, final state, the killed attempt's rows) of a run with --tensorboard and
    --val_every=2, killed after logging steps 6 and 7 past its newest checkpoint (4),
    resumed to 8 with --print_every=4."""
    tiny_cfg, _ = tiny_run  # Its scene (16x16, one val view) and compiled train step.
    root = tmp_path_factory.mktemp("tensorboard")
    cfg = dataclasses.replace(
        tiny_cfg, train_dir=str(root / "run"), print_every=2, checkpoint_every=4,
        val_every=2, tensorboard=True,
    )  # fmt: skip
    train_lib.train(cfg, until_step=KILLED_AT)
    # A kill before step 7's checkpoint was committed: its rows, renders, events remain.
    shutil.rmtree(root / "run" / "checkpoints" / str(KILLED_AT))
    killed_rows = _rows(root / "run")
    # TensorBoards watching the run: they have read the killed attempt's events.
    folder = root / "run" / tensorboard_log.FOLDER
    live = (_events(folder), _server_reader(folder))
    cfg = dataclasses.replace(cfg, print_every=4, allow_config_change=True)
    state = train_lib.train(cfg, until_step=LAST_STEP)
    return cfg, state, killed_rows, live


@pytest.mark.slow
def test_scalars_equal_metrics_jsonl_across_a_kill_and_resume(resumed_run):
    cfg, _, killed_rows, live = resumed_run
    train_dir = pathlib.Path(cfg.train_dir)
    # What the resumed run must hide: the killed attempt's rows past its checkpoint.
    assert [r["step"] for r in killed_rows if "loss" in r] == [2, 4, 6, KILLED_AT]
    rows = _rows(train_dir)
    progress = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_psnr" in r]
    assert [r["step"] for r in progress] == [2, 4, 8]
    assert [r["step"] for r in val] == [2, 4, 6, 8]  # Step 6's from the resumed run.
    # Event files hold float32: the rows' values rounded so.
    expected = {
        f"train/{name}": [(r["step"], np.float32(r[name])) for r in progress]
        for name in set(progress[0]) - {"step"}
    }
    expected["val/psnr"] = [(r["step"], np.float32(r["val_psnr"])) for r in val]
    for reader, scalars in _scalars_as_read(train_dir / tensorboard_log.FOLDER, live).items():
        assert sorted(scalars) == sorted(expected), reader
        for tag, points in expected.items():
            assert scalars[tag] == points, (reader, tag)


@pytest.mark.slow
def test_validation_panels_are_the_render_of_the_view(resumed_run):
    cfg, state, *_ = resumed_run
    train_dir = pathlib.Path(cfg.train_dir)
    pngs = sorted(p.name for p in (train_dir / "val").iterdir())
    assert pngs == [f"step_{s:06d}.png" for s in (2, 4, 6, 8)]
    last = iio.imread(train_dir / "val" / "step_000008.png")
    assert last.shape == (8, 3 * 8, 3)  # 16x16 images at --val_factor=2, three panels.

    # The view as the reader makes it at twice the factor (its own downsampling and focal).
    split = datasets.load_split(dataclasses.replace(cfg, factor=2 * cfg.factor), "val")
    rays = datasets.camera_rays(8, 8, split.focal, split.camera_to_worlds[0], cfg)
    rendered = model.render_image(state.model, rays, cfg, cfg.chunk, devices.device_mesh())
    np.testing.assert_array_equal(last[:, :8], to_uint8(split.images[0]))
    np.testing.assert_array_equal(last[:, 8:16], to_uint8(rendered["rgb"]))
    assert last[:, 16:].std() > 0  # The depth panel shows something.
    psnr = [r["val_psnr"] for r in _rows(train_dir) if r.get("step") == 8 and "val_psnr" in r]
    assert psnr == [pytest.approx(image_quality.psnr(rendered["rgb"], split.images[0]), rel=1e-6)]

    images = _events(train_dir / tensorboard_log.FOLDER).Images("val/truth_render_depth")
    assert [e.step for e in images] == [2, 4, 6, 8]
    np.testing.assert_array_equal(iio.imread(images[-1].encoded_image_string), last)


@pytest.mark.slow
def test_validation_renders_leave_training_unchanged(resumed_run, tmp_path):
    cfg, state, *_ = resumed_run
    plain = dataclasses.replace(cfg, train_dir=str(tmp_path), val_every=0, tensorboard=False)
    straight = train_lib.train(plain, until_step=LAST_STEP)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_evaluation_means_go_to_tensorboard_once_per_step(resumed_run):
    cfg, state, *_ = resumed_run
    train_dir = pathlib.Path(cfg.train_dir)
    first = train_lib.evaluate_at_end(cfg, state)
    again = train_lib.evaluate_at_end(cfg, state)  # The same step evaluated again.
    saved = json.loads((train_dir / "eval_test_8" / "metrics.json").read_text())
    assert saved["psnr"] == first["psnr"] == again["psnr"]
    expected = {f"eval_test/{name}": [(8, np.float32(saved[name]))] for name in ("psnr", "ssim")}
    folder = train_dir / tensorboard_log.FOLDER / "eval_test"
    for reader, scalars in _scalars_as_read(folder).items():
        assert scalars == expected, reader


@pytest.mark.slow
def test_an_evaluation_adds_its_means_to_a_tensorboard_run(resumed_run):
    # jaxnerf.eval's path: evaluation.evaluate_run of the restored state.
    cfg, state, *_ = resumed_run
    train_dir = pathlib.Path(cfg.train_dir)
    result = evaluation.evaluate_run(cfg, state, "val", 0, 1, None)
    saved = json.loads((train_dir / "eval_val_8" / "metrics.json").read_text())
    assert saved["psnr"] == result["psnr"] and saved["num_images"] == 1
    expected = {f"eval_val/{name}": [(8, np.float32(saved[name]))] for name in ("psnr", "ssim")}
    folder = train_dir / tensorboard_log.FOLDER / "eval_val"
    for reader, scalars in _scalars_as_read(folder).items():
        assert scalars == expected, reader
    # A run trained without --tensorboard gets no event files from an evaluation.
    plain = dataclasses.replace(cfg, tensorboard=False, train_dir=str(train_dir / "plain"))
    evaluation.evaluate_run(plain, state, "val", 0, 1, None)
    assert not (train_dir / "plain" / tensorboard_log.FOLDER).exists()


def test_missing_tensorboardx_is_refused_before_anything_is_written(
    tiny_run, tmp_path, monkeypatch
):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import raises ImportError
    cfg = dataclasses.replace(tiny_run[0], train_dir=str(tmp_path / "run"), tensorboard=True)
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[tensorboard\]'"):
        train_lib.train(cfg, until_step=2)
    assert not (tmp_path / "run").exists()


def test_a_val_factor_that_does_not_divide_the_view_is_refused(tiny_run, tmp_path):
    cfg = dataclasses.replace(
        tiny_run[0], train_dir=str(tmp_path / "run"), val_every=2, val_factor=3
    )
    with pytest.raises(ConfigError, match=r"--val_factor=3 does not divide the 16x16"):
        train_lib.train(cfg, until_step=2)
    assert not (tmp_path / "run").exists()
