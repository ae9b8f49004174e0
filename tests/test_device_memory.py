"""Each paper preset's train step fits a 16 GB GPU's memory, as XLA assigns it."""

import dataclasses

import pytest

from experiments import device_memory
from jaxnerf import config as config_lib


@pytest.mark.slow
@pytest.mark.parametrize("preset", device_memory.PAPER_PRESETS)
def test_paper_preset_step_fits_a_16_gb_gpu(preset):
    config = device_memory.preset_config(preset)
    _, views, height, width = device_memory.paper_scene(config)
    memory = device_memory.train_step_memory(config, views * height * width)
    # The ray store alone is 12 floats a ray, and it is one of the arguments.
    assert memory.arguments >= views * height * width * 12 * 4
    usable = device_memory.COMMON_GPU_BYTES * device_memory.JAX_POOL_FRACTION
    assert memory.peak <= usable, (
        f"{preset}'s train step needs {memory.peak / 1e9:.1f} GB on its paper scene, over "
        f"the {usable / 1e9:.0f} GB jax takes of a 16 GB GPU: set --group_rays in "
        f"experiments/{preset}.flags (docs/performance.md, device memory)"
    )


def test_grouping_bounds_the_step_temporaries():
    """A second path: the same tiny step in one group and in four; the grouped step's
    temporaries are smaller (the check above depends on XLA seeing the groups)."""
    base = config_lib.Config(
        batch_size=256, num_coarse_samples=8, num_fine_samples=8, net_depth=2, net_width=64,
        net_width_viewdirs=32,
    ).for_compile()
    whole = device_memory.train_step_memory(dataclasses.replace(base, group_rays=256), 4096)
    grouped = device_memory.train_step_memory(dataclasses.replace(base, group_rays=64), 4096)
    assert grouped.temporaries < 0.5 * whole.temporaries
