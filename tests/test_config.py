import dataclasses

import pytest

from jaxnerf import config as config_lib
from jaxnerf import config_flags, option_rules
from jaxnerf.config import Config
from jaxnerf.errors import ConfigError
from jaxnerf.nerf import occupancy_grid as grid_lib
from jaxnerf.nerf.samplers import registry as samplers
from tests.conftest import REPO_ROOT


def test_demo_flagfile_is_the_preset_the_package_ships():
    # The one preset written once: experiments/demo.flags, beside the other presets, is
    # the file the package ships (what `python -m jaxnerf.train` runs with no flags).
    shipped = config_flags.DEMO_FLAGFILE
    assert (REPO_ROOT / "experiments" / "demo.flags").read_bytes() == shipped.read_bytes()
    assert config_flags.demo_preset() == config_flags.read_flagfile(shipped)
    assert config_flags.demo_preset()["sampler"] == "occupancy"


PRESETS = sorted(p.stem for p in (REPO_ROOT / "experiments").glob("*.flags"))


def test_the_presets_are_all_found():
    assert {"blender_paper", "llff_paper", "llff_cpu_occupancy", "demo_hierarchical"} <= set(
        PRESETS
    )


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_valid_configs(name):
    values = config_flags.read_flagfile(REPO_ROOT / "experiments" / f"{name}.flags")
    Config(**values).validate()


def test_paper_preset_is_the_paper():
    cfg = Config(**config_flags.read_flagfile(REPO_ROOT / "experiments" / "blender_paper.flags"))
    assert (cfg.num_coarse_samples, cfg.num_fine_samples, cfg.batch_size) == (64, 128, 4096)
    assert (cfg.net_depth, cfg.net_width, cfg.num_freqs_xyz, cfg.num_freqs_dir) == (8, 256, 10, 4)
    assert (cfg.lr_init, cfg.lr_final) == (5e-4, 5e-6)


@pytest.mark.parametrize(
    "field, value",
    [
        ("batch_size", 0),
        ("batch_size", -3),
        ("near", 7.0),
        ("num_fine_samples", -1),
        ("factor", 0),
        ("chunk", -1),
        ("group_rays", -2),
    ],
)
def test_out_of_range_values_name_the_flag(field, value):
    with pytest.raises(ConfigError, match=f"--{field}"):
        dataclasses.replace(Config(), **{field: value}).validate()


def test_json_round_trip(tmp_path):
    cfg = dataclasses.replace(Config(), net_width=64, lindisp=True, train_dir="x")
    cfg.save(tmp_path / "config.json")
    assert Config.load(tmp_path / "config.json") == cfg
    assert cfg.for_compile() == dataclasses.replace(cfg, train_dir="")
    (tmp_path / "bad.json").write_text('{"net_width": 3, "colour": 1}')
    with pytest.raises(ConfigError, match="colour"):
        Config.load(tmp_path / "bad.json")


@pytest.mark.slow
@pytest.mark.parametrize(
    "sampler, encoding", [("hierarchical", "positional"), ("occupancy", "positional"),
                          ("occupancy", "hash")]
)  # fmt: skip
def test_rendering_reads_none_of_the_train_step_only_fields(tiny_config, sampler, encoding):
    # for_rendering() resets them so that runs differing only in them share compiled
    # render and init programs: rendering with every one of them changed, through the
    # full static config, must give the same image.
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxnerf.nerf import model
    from jaxnerf.nerf.rays import Rays, unit_vectors

    base = dataclasses.replace(
        tiny_config, sampler=sampler, grid_resolution=8, march_steps=32, samples_per_ray=8,
        encoding=encoding, hash_levels=2, hash_log2_table_size=8, hash_coarsest_resolution=4,
        hash_finest_resolution=8,
    )  # fmt: skip
    changed = dataclasses.replace(
        base, batch_size=32, max_steps=7, lr_init=1.0, lr_final=0.5, lr_warmup_steps=3,
        lr_warmup_mult=0.5, lr_schedule="exponential_original", lr_decay_steps=5,
        adam_eps=0.1, seed=9, density_noise=2.0, grid_update_every=3, grid_update_cells=5,
        grid_update_occupied_cells=6,
        grid_warmup_steps=4, grid_decay=0.5, samples_per_ray=3, cull_samples_per_ray=2,
        max_samples_per_ray=2, compaction="per_ray", train_piece_samples=4,
        hash_lr_mult=3.0, hash_adam_beta1=0.5, hash_adam_beta2=0.9, hash_adam_eps=1e-3,
        interlevel_loss_weight=0.5, distortion_loss_weight=0.1, proposal_anneal_steps=5,
    )  # fmt: skip
    unchanged = [f for f in config_lib._TRAIN_STEP_ONLY if getattr(changed, f) == getattr(base, f)]
    assert unchanged == []
    assert changed.for_rendering() == base.for_rendering()
    params = samplers.init_params(jax.random.key(0), base)
    rng = np.random.default_rng(0)
    directions = jnp.asarray(rng.normal(size=(16, 3)), jnp.float32)
    origins = -3.0 * unit_vectors(directions)
    rays = Rays(origins, directions, unit_vectors(directions))
    grid = None
    if sampler == "occupancy":
        occupied = jnp.ones((8, 8, 8), bool).at[:4].set(False)
        grid = grid_lib.OccupancyGrid(jnp.zeros((8, 8, 8)), occupied)
    trained = model.TrainedModel(params, grid)
    full = model.render_chunk(trained, rays, changed.for_compile(), None)
    normalized = model.render_chunk(trained, rays, base.for_rendering(), None)
    assert full.keys() == normalized.keys()
    for name in full:
        np.testing.assert_array_equal(full[name], normalized[name])


_RULES = ("resume", "compiled", "train_step_only", "compared_on_resume")


def test_every_field_declares_its_help_and_rules():
    # Through _field: the field sets (SAFE_TO_CHANGE_ON_RESUME and the others) are read
    # off this metadata, so a field declared otherwise would break them.
    for field in config_lib.config_fields():
        assert set(field.metadata) == {"help", "minimum", *_RULES}, field.name
        assert isinstance(field.metadata["help"], str) and field.metadata["help"].strip()
        assert field.metadata["resume"] in option_rules.RESUME_RULES, field.name
        for rule in _RULES[1:]:
            assert isinstance(field.metadata[rule], bool), (field.name, rule)
        assert field.metadata["minimum"] in (None, 0, 1), field.name


def test_the_field_rules_agree():
    not_compiled = config_lib._NOT_COMPILED
    # The train step is compiled: a field only it reads is read by jitted code.
    assert not config_lib._TRAIN_STEP_ONLY & not_compiled
    # A field whose change resuming does not even see must not change what jitted
    # code computes.
    assert config_lib.NOT_COMPARED_ON_RESUME <= not_compiled
    # The permission to change fields on resume is itself no change of the run.
    assert "allow_config_change" in config_lib.NOT_COMPARED_ON_RESUME
    # Where the files are may change on resume: it is no setting.
    assert {"data_dir", "train_dir"} <= config_lib.SAFE_TO_CHANGE_ON_RESUME & not_compiled


def _another_value(value):
    """A value of the same type as value, unequal to it."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, str):
        return value + "x"
    return value + 1


def test_each_field_set_is_what_its_user_leaves_out():
    from jaxnerf.runs import run_config

    fields = config_lib.config_fields()
    base = Config()
    changed = dataclasses.replace(base, **{f.name: _another_value(f.default) for f in fields})

    def at_default(config):
        return {f.name for f in fields if getattr(config, f.name) == f.default}

    assert at_default(changed.for_compile()) == config_lib._NOT_COMPILED
    assert at_default(changed.for_rendering()) == (
        config_lib._NOT_COMPILED | config_lib._TRAIN_STEP_ONLY
    )
    compared = set(run_config.config_changes(base, changed))
    assert compared == {f.name for f in fields} - config_lib.NOT_COMPARED_ON_RESUME


def test_each_field_with_a_minimum_refuses_the_value_below_it():
    bounded = [f for f in config_lib.config_fields() if f.metadata["minimum"] is not None]
    assert {"batch_size", "num_fine_samples", "hash_levels"} <= {f.name for f in bounded}
    Config().validate()
    for f in bounded:
        below = dataclasses.replace(Config(), **{f.name: f.metadata["minimum"] - 1})
        with pytest.raises(ConfigError, match=f"--{f.name} must be"):
            below.validate()
        # The minimum itself passes the bound (other rules may still refuse it).
        at = dataclasses.replace(Config(), **{f.name: f.metadata["minimum"]})
        try:
            at.validate()
        except ConfigError as e:
            assert f"--{f.name} must be" not in str(e), e


def test_every_integer_field_has_a_minimum_or_its_own_check():
    # These are checked by rules of their own in validate(): -1 or 0 mean "unset".
    own_checks = {"lr_decay_steps", "val_every", "val_factor", "viewer_port", "num_processes",
                  "process_id"}  # fmt: skip
    unbounded = {
        f.name
        for f in config_lib.config_fields()
        if type(f.default) is int and f.metadata["minimum"] is None
    }
    assert unbounded == own_checks


def test_the_demo_preset_lies_beneath_the_bare_command_only():
    from jaxnerf import train

    demo = config_flags.demo_preset()
    assert train.underlying_preset("", ["train"]) == demo
    assert train.underlying_preset("", ["train", "--max_steps=5"]) == demo
    assert train.underlying_preset("", ["train", "--flagfile=experiments/demo.flags"]) is None
    assert train.underlying_preset("", ["train", "-flagfile", "x.flags"]) is None
    assert train.underlying_preset("runs/scene", ["train"]) is None
    # What it keeps apart: a hierarchical preset over the demo's occupancy settings.
    hierarchical = config_flags.read_flagfile(REPO_ROOT / "experiments" / "demo_hierarchical.flags")
    with pytest.raises(ConfigError, match="random_background"):
        Config(**{**demo, **hierarchical}).validate()


def test_a_saved_config_of_an_unknown_sampler_is_refused_naming_the_file(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(Config(sampler="warp").to_json())
    with pytest.raises(ConfigError, match=r"config.json names --sampler='warp', none of hier"):
        Config.load(path)
    path.write_text(Config(sampler="proposal").to_json())
    assert Config.load(path).sampler_kind.name == "proposal"
