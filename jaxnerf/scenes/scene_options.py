"""The scene's options: which scene, read how, at what size, between which bounds.

A part of the one Config (jaxnerf/config.py composes it): the fields that the scene
readers and the rays read, and their checks. Imports nothing of the package but the
option rules, so that the config can be built before any layer's code.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from jaxnerf.errors import ConfigError
from jaxnerf.option_rules import option

# The values of --dataset.
DATASETS = ("blender", "llff", "deepvoxels")


@dataclasses.dataclass(frozen=True)
class SceneOptions:
    """The scene's fields of Config."""

    dataset: str = option(
        "blender",
        "Dataset format: 'blender' (nerf_synthetic), 'llff' or 'deepvoxels' (the DeepVoxels "
        "scenes, the paper's Diffuse Synthetic 360).",
    )
    data_dir: str = option(
        "",
        "Scene folder. Empty: the built-in procedural scene and demo preset.",
        resume="safe",
        compiled=False,
    )
    factor: int = option(1, "Integer image downsampling factor (area averaging).", minimum=1)
    image_width: int = option(
        0,
        "Train and evaluate at this image width in pixels, whatever the copy of the data: "
        "the height follows the aspect, and the integer downsampling factor is the data's "
        "own width over this (LLFF: its capture size in poses_bounds.npy, read from "
        "images_N/ where that folder exists). 0: --factor decides.",
        minimum=0,
    )
    white_background: bool = option(True, "Composite RGBA images (and renders) on white.")
    near: float = option(
        2.0,
        "Near bound of the samples along each ray. Unset with --dataset=deepvoxels: the mean "
        "distance of the train cameras from the origin minus 1 (the NeRF code's rule).",
    )
    far: float = option(
        6.0,
        "Far bound of the samples along each ray. Unset with --dataset=deepvoxels: that "
        "distance plus 1.",
    )
    pixel_centers: bool = option(False, "Cast rays through pixel centres (paper code: corners).")
    ndc: bool = option(True, "LLFF: sample in normalized device coordinates (near 0, far 1).")
    llff_hold: int = option(8, "LLFF: every N-th image is held out for test.", minimum=0)
    spherify: bool = option(False, "LLFF: recentre a 360-degree capture (turns NDC off).")
    num_train_images: int = option(
        0,
        "Train on N of the training images (0: all; the paper's Table 2 uses 25 and 50): "
        "image i of the N is number round(i (total - 1) / (N - 1)), halves up, of the "
        "split in file order, so the first and last are always in.",
        minimum=0,
    )

    @property
    def use_ndc(self) -> bool:
        """Whether rays are warped to NDC: forward-facing LLFF scenes only."""
        return self.dataset == "llff" and self.ndc and not self.spherify

    def check_scene(self) -> None:
        """Raises ConfigError naming the flag when the scene's fields disagree."""
        if self.image_width and self.factor != 1:
            raise ConfigError(
                f"--image_width={self.image_width} and --factor={self.factor} both set the "
                "image size; give one (--image_width means the same pixels on any copy)."
            )
        if self.dataset not in DATASETS:
            raise ConfigError(
                f"--dataset must be 'blender', 'llff' or 'deepvoxels', got {self.dataset!r}."
            )
        if not 0 <= self.near < self.far:
            raise ConfigError(f"Need 0 <= --near < --far, got near={self.near}, far={self.far}.")
        if self.use_ndc and self.far > 1:
            raise ConfigError(
                f"--near={self.near:g} --far={self.far:g} with NDC rays (--dataset=llff, "
                "--ndc): depths along NDC rays run from 0 at the near plane to 1 at infinity, "
                "so samples past 1 lie beyond infinity. Leave --near and --far unset (NDC "
                "uses 0 and 1), give values in [0, 1], or pass --nondc."
            )


# --near/--far for NDC rays when the user gives none.
NDC_BOUNDS = {"near": 0.0, "far": 1.0}

# A function of --data_dir reading the --near/--far of a scene whose bounds are data:
# {"near": ..., "far": ...}, raising ConfigError or DataError when it cannot.
BoundsReader = Callable[[str], dict[str, float]]
# Dataset name -> the BoundsReader of its scenes, None where their bounds are flags.
BoundsReaderOf = Callable[[str], BoundsReader | None]
