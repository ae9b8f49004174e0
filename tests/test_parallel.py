"""Data parallelism: N devices and P processes train and render as one device does."""

import dataclasses
import json
import os
import pathlib
import socket
import subprocess
import sys
import types

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from jaxnerf import config as config_lib
from jaxnerf import devices
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, DataError
from jaxnerf.nerf import model
from jaxnerf.runs import checkpoints
from jaxnerf.scenes import builtin, datasets
from jaxnerf.training import ray_store, train_step
from tests.conftest import device_rays

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def odd_scene(tmp_path_factory):
    # 5 train images of 15x15: 1125 rays, which neither 2 processes (2 + 3 images) nor
    # 4 devices split evenly, so the store needs padding and per-image offsets.
    root = tmp_path_factory.mktemp("parallel")
    return builtin.write_builtin_scene(
        root / "s", image_size=15, num_train=5, num_val=1, num_test=1
    )


@pytest.fixture(scope="module")
def odd_config(tiny_config, odd_scene):
    # The run of the two-process test; the other tests reuse its compiled step.
    return dataclasses.replace(
        tiny_config, data_dir=str(odd_scene), max_steps=4, checkpoint_every=2, print_every=2
    )


STEPS = 4  # odd_config.max_steps: the plain run is also the two-process run's reference.


@pytest.fixture(scope="module")
def plain_run(odd_config):
    """The single-device reference: STEPS steps of the plain (layout-free) train step."""
    cfg = odd_config.for_compile()
    split = datasets.load_split(odd_config, "train")
    rays, pixels = device_rays(*datasets.split_rays(split, cfg))
    state = train_step.init_state(cfg)
    init = _flat(state.params)
    for _ in range(STEPS):
        state, stats = train_step.train_step(state, rays, pixels, cfg)
    return {"init": init, "state": state, "loss": float(stats["loss"]), "num_rays": len(pixels)}


def _clean_env(**extra):
    """The environment of a child jax process: CPU, this checkout, no proxies."""
    env = {k: v for k, v in os.environ.items() if "proxy" not in k.lower()}
    # The suite's compile settings (conftest.py), and the test's own flags after them.
    xla_flags = " ".join([env.get("XLA_FLAGS", ""), extra.pop("XLA_FLAGS", "")]).strip()
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO_ROOT), PYTHONUNBUFFERED="1", **extra)
    env["XLA_FLAGS"] = xla_flags
    return env


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


@pytest.mark.slow
def test_one_device_mesh_step_is_the_plain_step_bit_for_bit(odd_config, plain_run):
    """The sharded code path on one device changes nothing in the single-device results."""
    cfg = odd_config.for_compile()
    mesh = devices.device_mesh(jax.devices()[:1])
    store_rays, store_pixels, layout, _ = ray_store.load_train_rays(odd_config, mesh)
    assert layout.image_offsets is None and layout.num_rays == plain_run["num_rays"]
    sharded = devices.replicate(train_step.init_state(cfg), mesh)
    for _ in range(STEPS):
        sharded, stats = train_step.train_step(sharded, store_rays, store_pixels, cfg, layout)
    plain = plain_run["state"]
    assert np.array_equal(_flat(plain.params), _flat(sharded.params))
    assert np.array_equal(_flat(plain.opt_state), _flat(sharded.opt_state))
    assert plain_run["loss"] == float(stats["loss"])


@pytest.mark.parametrize(
    "values, flag",
    [
        ({"num_processes": 2, "process_id": 1}, "--coordinator_address"),
        ({"coordinator_address": "10.0.0.1:1234", "num_processes": 2}, "--process_id"),
        ({"coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 2}, "0..num"),
        ({"coordinator_address": "10.0.0.1", "num_processes": 2, "process_id": 0}, "host:port"),
    ],
)
def test_bad_process_flags_are_refused(values, flag):
    with pytest.raises(ConfigError, match=flag):
        Config(**values).validate()


def test_process_flags_neither_recompile_nor_block_a_resume():
    joined = Config(coordinator_address="10.0.0.1:1234", num_processes=2, process_id=1).validate()
    Config(coordinator_address="auto").validate()
    assert joined.for_compile() == Config().for_compile()
    assert {"coordinator_address", "num_processes", "process_id"} <= (
        config_lib.SAFE_TO_CHANGE_ON_RESUME
    )


def _stand_in_mesh(processes, devices_per_process):
    devices = [
        types.SimpleNamespace(process_index=p, id=p * devices_per_process + i, platform="cpu")
        for p in range(processes)
        for i in range(devices_per_process)
    ]
    return types.SimpleNamespace(devices=np.array(devices, dtype=object), size=len(devices))


@pytest.mark.parametrize("num_images,processes,per_process", [(5, 2, 2), (7, 3, 1), (4, 1, 4)])
def test_layout_puts_each_ray_in_its_process_block(num_images, processes, per_process):
    rays_per_image = 3
    mesh = _stand_in_mesh(processes, per_process)
    layout, starts, block = ray_store.layout_for(mesh, num_images, rays_per_image)
    assert block % per_process == 0
    rays = np.arange(layout.num_rays)
    slots = np.asarray(layout.slots(rays))
    owner = np.searchsorted(starts, rays // rays_per_image, side="right") - 1
    # Within its owner's block, ray u sits at its place among that owner's rays.
    np.testing.assert_array_equal(slots - owner * block, rays - np.take(starts, owner) * 3)
    assert len(set(slots.tolist())) == len(slots) and slots.max() < processes * block
    if processes == 1:
        assert layout.image_offsets is None


def test_fewer_images_than_processes_is_refused():
    with pytest.raises(DataError, match="fewer than the 3 processes"):
        ray_store.layout_for(_stand_in_mesh(3, 1), 2, 4)


def _write_llff(root, num_images=6, size=(6, 8)):
    rng = np.random.default_rng(0)
    (root / "images_8").mkdir(parents=True)
    rows = []
    for i in range(num_images):
        image = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        iio.imwrite(root / "images_8" / f"img_{i:02d}.png", image)
        pose = np.concatenate([np.eye(3), rng.normal(size=(3, 1)) * 0.1], axis=1)
        hwf = np.array([[size[0] * 8], [size[1] * 8], [50.0]])
        rows.append(np.concatenate([np.concatenate([pose, hwf], 1).ravel(), [1.0, 5.0]]))
    np.save(root / "poses_bounds.npy", np.array(rows))
    return root


@pytest.mark.parametrize("dataset", ["blender", "llff"])
def test_a_share_of_images_is_that_slice_of_the_split(dataset, odd_config, tmp_path):
    cfg = odd_config
    if dataset == "llff":
        data_dir = _write_llff(tmp_path / "llff")
        cfg = dataclasses.replace(
            cfg, dataset="llff", data_dir=str(data_dir), llff_hold=3, factor=8
        )
    whole = datasets.load_split(cfg, "train")
    assert datasets.count_images(cfg, "train") == len(whole.names)
    share = datasets.load_split(cfg, "train", (1, 3))
    np.testing.assert_array_equal(share.images, whole.images[1:3])
    np.testing.assert_array_equal(share.camera_to_worlds, whole.camera_to_worlds[1:3])
    assert share.names == whole.names[1:3] and share.focal == whole.focal


_FOUR_DEVICES_SCRIPT = """
import json, sys
import jax, numpy as np
from jaxnerf import devices
from jaxnerf.nerf import model
from jaxnerf.scenes import datasets
from jaxnerf.training import ray_store, train_step
from jaxnerf.config import Config

data_cfg = Config(**json.loads(sys.argv[1]))
cfg, steps = data_cfg.for_compile(), int(sys.argv[3])
assert len(jax.devices()) == 4, jax.devices()
flat = lambda tree: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])
out = {}
mesh = devices.device_mesh()
store_rays, store_pixels, layout, _ = ray_store.load_train_rays(data_cfg, mesh)
state = devices.replicate(train_step.init_state(cfg), mesh)
# Compiled once, run and inspected: the store must never be gathered whole.
step = train_step.train_step.lower(state, store_rays, store_pixels, cfg, layout).compile()
rows = f"[{store_pixels.shape[0]},3]"
out["store_gathers"] = np.array(sum(
    rows in line for line in step.as_text().splitlines()
    if "all-gather" in line or "all-to-all" in line))
out["init"] = flat(state.params)
for _ in range(steps):
    state, stats = step(state, store_rays, store_pixels)
out["params"], out["loss"] = flat(state.params), np.array(float(stats["loss"]))
out["store_devices"] = np.array(len(store_rays.origins.sharding.device_set))
out["padding"] = np.array(store_pixels.shape[0] - layout.num_rays)

test = datasets.load_split(data_cfg, "test")
rays = datasets.camera_rays(test.height, test.width, test.focal, test.camera_to_worlds[0], cfg)
image = model.render_image(train_step.init_state(cfg).model, rays, cfg, data_cfg.chunk, mesh)
for key in ("rgb", "depth", "acc"):
    out[f"render_{key}"] = image[key]
np.savez(sys.argv[2], **out)
"""


@pytest.mark.slow
def test_four_devices_train_and_render_like_one(odd_config, plain_run, tmp_path):
    values = json.dumps(dataclasses.asdict(odd_config))
    script = [_FOUR_DEVICES_SCRIPT, values, str(tmp_path / "out.npz"), str(STEPS)]
    result = subprocess.run(
        [sys.executable, "-c", *script],
        env=_clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
        capture_output=True,
        text=True,
        timeout=150,
        cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    out = np.load(tmp_path / "out.npz")
    assert int(out["store_devices"]) == 4 and int(out["padding"]) > 0
    # Only the batch's rays travel between devices, never the store.
    assert int(out["store_gathers"]) == 0
    np.testing.assert_array_equal(out["init"], plain_run["init"])
    plain = _flat(plain_run["state"].params)
    assert np.abs(plain - plain_run["init"]).max() > 1e-3  # Far beyond the tolerance below.
    np.testing.assert_allclose(out["params"], plain, rtol=1e-4, atol=2e-6)
    np.testing.assert_allclose(float(out["loss"]), plain_run["loss"], rtol=1e-5)

    cfg = odd_config.for_compile()
    test = datasets.load_split(odd_config, "test")
    rays = datasets.camera_rays(test.height, test.width, test.focal, test.camera_to_worlds[0], cfg)
    whole = model.render_image(train_step.init_state(cfg).model, rays, cfg, odd_config.chunk)
    for key in ("rgb", "depth", "acc"):
        np.testing.assert_allclose(out[f"render_{key}"], whole[key], atol=1e-5)


@pytest.mark.slow
def test_train_refuses_a_batch_the_devices_do_not_divide(odd_scene, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "jaxnerf.train", f"--data_dir={odd_scene}", "--batch_size=66"]
        + [f"--train_dir={tmp_path / 'run'}"],
        env=_clean_env(XLA_FLAGS="--xla_force_host_platform_device_count=4"),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO_ROOT,
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert "--batch_size=66 does not divide by the 4 cpu device(s)" in result.stderr
    assert (
        "--batch_size=64 or --batch_size=68" in result.stderr
    )  # Nothing saved: the corrected command starts afresh rather than as a changed config.
    assert not (tmp_path / "run" / "config.json").exists()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _flags(config: Config) -> list[str]:
    """Command-line flags that rebuild config (fields differing from the defaults)."""
    out = []
    for field in dataclasses.fields(Config):
        value = getattr(config, field.name)
        if value != field.default:
            out.append(f"--{field.name}={str(value).lower() if isinstance(value, bool) else value}")
    return out


@pytest.mark.slow
def test_two_processes_train_like_one_and_checkpoint_once(odd_config, plain_run, tmp_path):
    cfg = odd_config
    address = f"127.0.0.1:{_free_port()}"
    run_dir = tmp_path / "two"
    command = [sys.executable, "-m", "jaxnerf.train", *_flags(cfg), f"--train_dir={run_dir}"]
    logs = [open(tmp_path / f"process_{i}.log", "w+") for i in range(2)]
    processes = []
    try:
        for i in range(2):
            flags_i = [f"--coordinator_address={address}", "--num_processes=2", f"--process_id={i}"]
            processes.append(
                subprocess.Popen(
                    command + flags_i,
                    env=_clean_env(),
                    stdout=logs[i],
                    stderr=subprocess.STDOUT,
                    cwd=REPO_ROOT,
                )
            )
        codes = [p.wait(timeout=150) for p in processes]
    finally:
        for p in processes:
            if p.poll() is None:
                p.kill()
                p.wait()
        texts = []
        for log in logs:
            log.seek(0)
            texts.append(log.read())
            log.close()
    assert codes == [0, 0], "\n----\n".join(t[-3000:] for t in texts)
    assert "step 4/4" in texts[0] and "step 4/4" not in texts[1]
    assert "2 process(es)" in texts[0]

    entries = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    assert entries == ["2", "4"]  # No second copy, no half-written temporary left.
    checkpointer = checkpoints.Checkpointer(run_dir)
    restored = checkpointer.restore(train_step.init_state(cfg))
    checkpointer.close()
    assert int(restored.step) == 4
    reference = _flat(plain_run["state"].params)
    assert np.abs(reference - plain_run["init"]).max() > 1e-3
    np.testing.assert_allclose(_flat(restored.params), reference, rtol=1e-4, atol=2e-6)
    # One writer: each progress row once, one config.
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4]
    assert Config.load(run_dir / "config.json").num_processes == 2
