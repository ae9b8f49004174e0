"""The NeRF paper's published figures, transcribed: Table 1, Table 2 and the
supplement's per-scene Tables 3-6, with the names of its datasets, scenes and Table 2
rows. One source for every report that sets ours beside them (jaxnerf/sweep/paper_table.py,
the sweep report).

Source: Mildenhall et al., "NeRF: Representing Scenes as Neural Radiance Fields for
View Synthesis", ECCV 2020 (arXiv:2003.08934v2).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple


class Figures(NamedTuple):
    """PSNR (dB), SSIM and LPIPS of one cell (LPIPS None: not computed)."""

    psnr: float
    ssim: float
    lpips: float | None


SOURCE = (
    "Mildenhall, Srinivasan, Tancik, Barron, Ramamoorthi, Ng: NeRF: Representing Scenes "
    "as Neural Radiance Fields for View Synthesis, ECCV 2020 (arXiv:2003.08934v2)"
)

# The datasets in the paper's order: --dataset -> its name in the paper, and the table of
# its per-scene results in the supplement.
DATASETS = {
    "deepvoxels": ("Diffuse Synthetic 360°", "Table 3"),
    "blender": ("Realistic Synthetic 360°", "Table 4"),
    "llff": ("Real Forward-Facing", "Table 5"),
}

# Each dataset's scenes in the order of its supplement table: folder name -> the paper's
# column name. The DeepVoxels release names its objects armchair, cube, greek and vase;
# the paper's Chair, Cube and Vase are plainly three of them, so Pedestal is greek (by
# elimination: the paper does not say).
SCENES = {
    "deepvoxels": {"armchair": "Chair", "greek": "Pedestal", "cube": "Cube", "vase": "Vase"},
    "blender": {
        "chair": "Chair",
        "drums": "Drums",
        "ficus": "Ficus",
        "hotdog": "Hotdog",
        "lego": "Lego",
        "materials": "Materials",
        "mic": "Mic",
        "ship": "Ship",
    },
    "llff": {
        "room": "Room",
        "fern": "Fern",
        "leaves": "Leaves",
        "fortress": "Fortress",
        "orchids": "Orchids",
        "flower": "Flower",
        "trex": "T-Rex",
        "horns": "Horns",
    },
}
_SCENE_ALIASES = {"deepvoxels": {"chair": "armchair", "pedestal": "greek"}}

# The Table 2 rows in the paper's order: key -> label.
ABLATION_ROWS = {
    "no_pe_vd_h": "1) No PE, VD, H",
    "no_pe": "2) No Pos. Encoding",
    "no_vd": "3) No View Dependence",
    "no_h": "4) No Hierarchical",
    "images_25": "5) Far Fewer Images (25)",
    "images_50": "6) Fewer Images (50)",
    "L5": "7) Fewer Frequencies (L=5)",
    "L15": "8) More Frequencies (L=15)",
    "complete": "9) Complete Model",
}


def _per_scene(
    dataset: str, psnr: Sequence[float], ssim: Sequence[float], lpips: Sequence[float]
) -> dict[str, Figures]:
    """One row of a supplement table (values in its column order) -> {scene: Figures}."""
    return {
        scene: Figures(*values)
        for scene, values in zip(SCENES[dataset], zip(psnr, ssim, lpips, strict=True), strict=True)
    }


# The paper's figures for NeRF ("Ours" in the paper). The test checks each supplement
# table against its means in Tables 1 and 2, to the paper's rounding.
PAPER: dict[str, Any] = {
    # Table 1: the mean over each dataset's scenes.
    "table1": {
        "deepvoxels": Figures(40.15, 0.991, 0.023),
        "blender": Figures(31.01, 0.947, 0.081),
        "llff": Figures(26.50, 0.811, 0.250),
    },
    # Supplement Tables 3 (DeepVoxels), 4 (Realistic Synthetic) and 5 (Real).
    "scenes": {
        "deepvoxels": _per_scene(
            "deepvoxels",
            [42.65, 41.44, 39.19, 37.32],
            [0.991, 0.986, 0.996, 0.992],
            [0.047, 0.024, 0.006, 0.017],
        ),
        "blender": _per_scene(
            "blender",
            [33.00, 25.01, 30.13, 36.18, 32.54, 29.62, 32.91, 28.65],
            [0.967, 0.925, 0.964, 0.974, 0.961, 0.949, 0.980, 0.856],
            [0.046, 0.091, 0.044, 0.121, 0.050, 0.063, 0.028, 0.206],
        ),
        "llff": _per_scene(
            "llff",
            [32.70, 25.17, 20.92, 31.16, 20.36, 27.40, 26.80, 27.45],
            [0.948, 0.792, 0.690, 0.881, 0.641, 0.827, 0.880, 0.828],
            [0.178, 0.280, 0.316, 0.171, 0.321, 0.219, 0.249, 0.268],
        ),
    },
    # Table 2: each ablation's mean over the 8 Realistic Synthetic scenes.
    "table2": {
        "no_pe_vd_h": Figures(26.67, 0.906, 0.136),
        "no_pe": Figures(28.77, 0.924, 0.108),
        "no_vd": Figures(27.66, 0.925, 0.117),
        "no_h": Figures(30.06, 0.938, 0.109),
        "images_25": Figures(27.78, 0.925, 0.107),
        "images_50": Figures(29.79, 0.940, 0.096),
        "L5": Figures(30.59, 0.944, 0.088),
        "L15": Figures(30.81, 0.946, 0.096),
        "complete": Figures(31.01, 0.947, 0.081),
    },
    # Supplement Table 6: the ablations per Realistic Synthetic scene (its row 9, the
    # complete model, is Table 4).
    "table6": {
        "no_pe_vd_h": _per_scene(
            "blender",
            [28.44, 23.11, 25.17, 32.24, 26.38, 24.69, 28.16, 25.12],
            [0.919, 0.896, 0.926, 0.955, 0.882, 0.905, 0.955, 0.810],
            [0.095, 0.168, 0.084, 0.104, 0.178, 0.111, 0.084, 0.261],
        ),
        "no_pe": _per_scene(
            "blender",
            [30.33, 24.54, 29.32, 33.16, 27.75, 27.79, 30.76, 26.55],
            [0.938, 0.918, 0.953, 0.956, 0.903, 0.933, 0.968, 0.824],
            [0.076, 0.104, 0.050, 0.124, 0.128, 0.079, 0.041, 0.261],
        ),
        "no_vd": _per_scene(
            "blender",
            [30.06, 23.41, 25.91, 32.65, 29.93, 24.96, 28.62, 25.72],
            [0.948, 0.906, 0.938, 0.961, 0.947, 0.912, 0.962, 0.828],
            [0.075, 0.148, 0.113, 0.112, 0.088, 0.102, 0.073, 0.220],
        ),
        "no_h": _per_scene(
            "blender",
            [31.32, 24.55, 29.25, 35.24, 31.42, 29.22, 31.74, 27.73],
            [0.951, 0.914, 0.956, 0.969, 0.951, 0.944, 0.973, 0.844],
            [0.065, 0.177, 0.056, 0.130, 0.072, 0.080, 0.039, 0.249],
        ),
        "images_25": _per_scene(
            "blender",
            [30.92, 22.62, 24.39, 32.77, 27.97, 26.55, 30.47, 26.57],
            [0.956, 0.895, 0.922, 0.966, 0.930, 0.925, 0.972, 0.832],
            [0.058, 0.173, 0.082, 0.123, 0.081, 0.079, 0.035, 0.229],
        ),
        "images_50": _per_scene(
            "blender",
            [32.19, 23.70, 27.45, 34.91, 31.53, 28.54, 32.33, 27.67],
            [0.963, 0.911, 0.948, 0.971, 0.957, 0.941, 0.979, 0.847],
            [0.051, 0.166, 0.057, 0.121, 0.055, 0.068, 0.029, 0.223],
        ),
        "L5": _per_scene(
            "blender",
            [32.19, 25.29, 30.73, 36.06, 30.77, 29.77, 31.66, 28.26],
            [0.959, 0.928, 0.965, 0.972, 0.947, 0.952, 0.973, 0.853],
            [0.055, 0.143, 0.038, 0.087, 0.071, 0.060, 0.029, 0.219],
        ),
        "L15": _per_scene(
            "blender",
            [32.87, 24.65, 29.92, 35.78, 32.50, 29.54, 32.86, 28.34],
            [0.967, 0.921, 0.962, 0.973, 0.961, 0.948, 0.980, 0.853],
            [0.047, 0.158, 0.045, 0.116, 0.050, 0.064, 0.027, 0.261],
        ),
    },
}
PAPER["table6"]["complete"] = PAPER["scenes"]["blender"]


# The digits the paper gives: PSNR to 0.01 dB, SSIM and LPIPS to 0.001.
DIGITS = {"psnr": 2, "ssim": 3, "lpips": 3}
