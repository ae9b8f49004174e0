import dataclasses
import json

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from jaxnerf import train as train_lib
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError, TrainingError
from jaxnerf.runs import checkpoints, evaluation, run_folder
from jaxnerf.scenes import builtin, datasets
from jaxnerf.training import train_step
from tests.conftest import device_rays, leaves_equal, step_statistic_names


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    return builtin.write_builtin_scene(
        root / "s", image_size=16, num_train=12, num_val=1, num_test=2
    )


@pytest.fixture(scope="module")
def scene_config(tiny_config, tiny_scene):
    # One max_steps for the training tests, which stop early with until_step: they share
    # one compiled train step.
    return dataclasses.replace(tiny_config, data_dir=str(tiny_scene), print_every=10, max_steps=24)


@pytest.mark.slow
def test_train_steps_lower_the_loss(scene_config):
    split = datasets.load_split(scene_config, "train")
    all_rays, all_pixels = device_rays(*datasets.split_rays(split, scene_config))
    cfg = dataclasses.replace(scene_config, max_steps=100).for_compile()
    state = train_step.init_state(cfg)
    losses = []
    for _ in range(60):
        state, stats = train_step.train_step(state, all_rays, all_pixels, cfg)
        losses.append(float(stats["loss"]))
    assert int(state.step) == 60
    assert set(stats) == step_statistic_names(cfg)
    assert np.mean(losses[-10:]) < 0.6 * np.mean(losses[:10])


def test_step_randomness_depends_only_on_seed_and_step(scene_config):
    a = train_step.step_key(scene_config, 5)
    b = train_step.step_key(dataclasses.replace(scene_config, max_steps=7), 5)
    c = train_step.step_key(scene_config, 6)
    assert np.array_equal(jax.random.key_data(a), jax.random.key_data(b))
    assert not np.array_equal(jax.random.key_data(a), jax.random.key_data(c))


def test_learning_rate_schedule(scene_config):
    cfg = dataclasses.replace(scene_config, lr_init=1e-2, lr_final=1e-4, max_steps=100)
    np.testing.assert_allclose(train_step.learning_rate(0, cfg), 1e-2, rtol=1e-6)
    np.testing.assert_allclose(train_step.learning_rate(50, cfg), 1e-3, rtol=1e-5)
    np.testing.assert_allclose(train_step.learning_rate(100, cfg), 1e-4, rtol=1e-5)
    warm = dataclasses.replace(cfg, lr_warmup_steps=10, lr_warmup_mult=0.1)
    np.testing.assert_allclose(train_step.learning_rate(0, warm), 1e-3, rtol=1e-5)
    np.testing.assert_allclose(train_step.learning_rate(50, warm), 1e-3, rtol=1e-5)


@pytest.mark.slow
def test_checkpoint_round_trip(scene_config, tmp_path):
    state = train_step.init_state(scene_config)
    state = state.replace(step=state.step + 7)
    checkpointer = checkpoints.Checkpointer(tmp_path, keep=2)
    checkpointer.save(state)
    other = train_step.init_state(dataclasses.replace(scene_config, seed=3))
    assert not leaves_equal(other.params, state.params)
    restored = checkpointer.restore(other)
    assert int(restored.step) == 7
    assert leaves_equal(restored.params, state.params)
    assert leaves_equal(restored.opt_state, state.opt_state)
    # The template the apps restore into (shapes alone, nothing computed) gives the same.
    shapes = train_step.state_shapes(scene_config)
    assert jax.tree.structure(shapes) == jax.tree.structure(state)
    for shape, leaf in zip(jax.tree.leaves(shapes), jax.tree.leaves(state), strict=True):
        assert isinstance(shape, jax.ShapeDtypeStruct)
        assert (shape.shape, shape.dtype) == (leaf.shape, leaf.dtype)
    from_shapes = checkpointer.restore(shapes)
    assert leaves_equal(from_shapes.params, state.params) and int(from_shapes.step) == 7
    assert leaves_equal(from_shapes.opt_state, state.opt_state)
    checkpointer.close()


@pytest.mark.slow
def test_resume_equals_uninterrupted_run(scene_config, tmp_path):
    cfg = dataclasses.replace(scene_config, max_steps=24, checkpoint_every=100, keep_checkpoints=2)
    straight = train_lib.train(dataclasses.replace(cfg, train_dir=str(tmp_path / "a")))
    resumed_cfg = dataclasses.replace(cfg, train_dir=str(tmp_path / "b"))
    first = train_lib.train(resumed_cfg, until_step=10)
    assert int(first.step) == 10
    resumed = train_lib.train(resumed_cfg)
    assert int(resumed.step) == 24
    assert leaves_equal(straight.params, resumed.params)
    assert leaves_equal(straight.opt_state, resumed.opt_state)
    rows = [
        json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["step"] for r in rows] == [10, 20, 24]
    assert {"step", "loss", "psnr", "rays_per_sec", "lr"} <= set(rows[0])
    assert checkpoints.Checkpointer(tmp_path / "b").latest_step() == 24


@pytest.mark.slow
def test_resume_refuses_a_changed_config(scene_config, tmp_path):
    cfg = dataclasses.replace(scene_config, train_dir=str(tmp_path))
    train_lib.train(cfg, until_step=2)
    with pytest.raises(ConfigError, match="net_width"):
        train_lib.train(dataclasses.replace(cfg, net_width=8), until_step=4)
    # Safe fields may change when asked: this continues to step 4.
    changed = dataclasses.replace(cfg, print_every=1, checkpoint_every=3)
    with pytest.raises(ConfigError, match="print_every.*--allow_config_change"):
        train_lib.train(changed, until_step=4)
    allowed = dataclasses.replace(changed, allow_config_change=True)
    assert int(train_lib.train(allowed, until_step=4).step) == 4
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["print_every"] == 1 and saved["allow_config_change"] is False


def test_evaluate_writes_images_and_metrics(scene_config, tmp_path):
    cfg = dataclasses.replace(scene_config, train_dir=str(tmp_path))
    train_lib.train(cfg, until_step=3)
    restored_cfg, state = run_folder.restore_run(str(tmp_path))
    result = evaluation.evaluate(restored_cfg, state.model, int(state.step), "test")
    out = tmp_path / "eval_test_3"
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["psnr"] == pytest.approx(result["psnr"]) and len(saved["images"]) == 2
    assert saved["ssim"] == pytest.approx(np.mean([r["ssim"] for r in saved["images"]]))
    for name in ("rgb_000.png", "depth_001.png", "acc_001.png"):
        assert (out / name).is_file()


def test_render_path_writes_frames_and_gif(scene_config, tmp_path):
    from jaxnerf import render

    cfg = dataclasses.replace(scene_config, train_dir=str(tmp_path))
    state = train_lib.train(cfg, until_step=2)
    out = render.render_path(cfg, state.model, 2, num_frames=2)
    assert out.name == "render_orbit_2"
    frames = iio.imread(out / "rgb.gif")
    assert frames.shape[:3] == (2, 16, 16)
    for name in ("rgb_000.png", "depth_001.png", "acc_001.png", "depth.gif"):
        assert (out / name).is_file()


def test_non_finite_steps_are_skipped_then_stop_training(scene_config, tmp_path, monkeypatch):
    real_split_rays = datasets.split_rays

    def nan_pixels(split, config):
        rays, pixels = real_split_rays(split, config)
        return rays, np.full_like(pixels, np.nan)

    monkeypatch.setattr(datasets, "split_rays", nan_pixels)
    cfg = dataclasses.replace(
        scene_config,
        train_dir=str(tmp_path),
        checkpoint_every=2,
        max_nonfinite_steps=3,
    )
    with pytest.raises(TrainingError, match="non-finite for 3 steps"):
        train_lib.train(cfg)
    # The checkpoint written on the way holds the untouched initial parameters.
    checkpointer = checkpoints.Checkpointer(tmp_path)
    assert checkpointer.latest_step() == 2
    restored = checkpointer.restore(train_step.init_state(cfg))
    assert leaves_equal(restored.params, train_step.init_state(cfg).params)
    checkpointer.close()


_XEON_FLAGS = "flags\t\t: fpu sse sse2 avx2 fma avx512f avx512bw avx512vl"


@pytest.mark.parametrize(
    "cpuinfo, native",
    [
        (f"processor\t: 0\n{_XEON_FLAGS}\n", False),
        (f"processor\t: 0\n{_XEON_FLAGS} avx512_bf16 amx_tile\n", True),
        ("processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n", True),  # Arm (Graviton3)
        ("processor\t: 0\nFeatures\t: fp asimd evtstrm crc32\n", False),  # Arm without BF16
        ("processor\t: 0\nmodel name\t: unknown\n", None),  # No flags to go by.
    ],
)
def test_cpu_bfloat16_support_is_read_from_cpuinfo_flags(cpuinfo, native):
    from jaxnerf import devices

    assert devices.cpu_has_bfloat16(cpuinfo) is native


def test_mixed_precision_on_a_cpu_without_bfloat16_warns_at_start(
    scene_config, tmp_path, monkeypatch, capsys
):
    from jaxnerf import devices

    cpuinfo = tmp_path / "cpuinfo"
    monkeypatch.setattr(devices, "CPUINFO", cpuinfo)
    mesh = devices.device_mesh()
    mixed = dataclasses.replace(scene_config, mixed_precision=True)
    cpuinfo.write_text(f"{_XEON_FLAGS}\n")
    warning = train_lib.slow_mixed_precision_warning(mixed, mesh)
    assert "--mixed_precision on a CPU without bfloat16" in warning
    assert str(cpuinfo) in warning and "--nomixed_precision" in warning
    assert train_lib.slow_mixed_precision_warning(scene_config, mesh) is None  # float32
    cpuinfo.write_text(f"{_XEON_FLAGS} avx512_bf16\n")
    assert train_lib.slow_mixed_precision_warning(mixed, mesh) is None
    cpuinfo.unlink()
    assert train_lib.slow_mixed_precision_warning(mixed, mesh) is None  # Unreadable.
    # The trainer prints it before its first step.
    cpuinfo.write_text(f"{_XEON_FLAGS}\n")
    train_lib.train(dataclasses.replace(mixed, train_dir=str(tmp_path / "run")), until_step=0)
    assert f"Warning: {warning}" in capsys.readouterr().out


def test_the_machine_names_the_cpu_model():
    from jaxnerf import devices

    xeon = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\nflags\t\t: fpu\n"
    assert devices.cpu_model(xeon) == "Intel(R) Xeon(R) CPU @ 2.20GHz"
    assert devices.cpu_model("flags : fpu\n")  # No model name: the platform's, never empty.
    epyc = "processor\t: 0\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
    assert devices.cpu_generation(epyc) == "family 26 model 2"
    assert devices.cpu_generation(xeon) == ""  # No numbers listed.
    info = devices.machine()
    assert info["cpu_cores"] >= 1 and info["jax"] == jax.__version__
    assert devices.machine_line(info).startswith(info["cpu_model"])
    epyc_info = {"cpu_model": "AMD EPYC", "cpu_generation": "family 26 model 2",
                 "cpu_bfloat16": True, "cpu_cores": 2, "jax": "0.10.2"}  # fmt: skip
    line = "AMD EPYC (family 26 model 2, bfloat16), 2 cores, jax 0.10.2"
    assert devices.machine_line(epyc_info) == line
    older = {"cpu_model": "AMD EPYC", "cpu_cores": 2, "jax": "0.10.2"}  # An older record.
    assert devices.machine_line(older) == "AMD EPYC, 2 cores, jax 0.10.2"


@pytest.mark.parametrize(
    "sampler, shown",
    [
        ("hierarchical", ""),
        ("occupancy", "  7.2 samples/ray  91% fit  3% empty  grid 12.5%"),
        ("proposal", "  interlevel 2.50e-02  distortion 1.00e-03"),
    ],
)
def test_the_progress_line_shows_the_statistics_its_sampler_declares(sampler, shown, capsys):
    from jaxnerf.runs import progress_log

    config = Config(sampler=sampler, max_steps=10, print_every=10)
    stats = {"loss": 0.01, "psnr": 20.0, "lr": 1e-3, "samples_per_ray": 7.21, "rays_fit": 0.91,
             "rays_empty": 0.03, "grid_occupied": 0.125, "interlevel_loss": 0.025,
             "distortion_loss": 0.001}  # fmt: skip
    progress = progress_log.Progress(config, 10, progress_log.MetricsLog(None, enabled=False))
    progress.step_done(10, stats)
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.startswith("step 10/10  loss 0.01000  psnr 20.00  lr 1.00e-03  ")
    assert line.split(" rays/s", 1)[1] == f"{shown}  eta ?"  # One step: no rate yet.
