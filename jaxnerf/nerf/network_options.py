"""The networks' options: how a point and a view direction are encoded (positional or
hash encoding) and the MLPs that read them.

A part of the one Config (jaxnerf/config.py composes it): the fields networks.py,
encoding.py and hash_encoding.py read, and their checks.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.option_rules import option

# The values of --encoding and --viewdir_encoding.
ENCODINGS = ("positional", "hash")
VIEWDIR_ENCODINGS = ("positional", "spherical_harmonics")


@dataclasses.dataclass(frozen=True)
class NetworkOptions:
    """The networks' and encodings' fields of Config."""

    encoding: str = option(
        "positional",
        "How the network sees a point: 'positional' (the paper's sines and cosines, "
        "num_freqs_xyz, into the net_depth x net_width MLP) or 'hash' (Instant-NGP's "
        "multiresolution hash encoding of the --grid_box box, the hash_* flags, into a "
        "density MLP of one 64-wide hidden layer and 16 outputs, the first the raw density, "
        "and a colour MLP of two 64-wide layers on those 16 and the encoded view "
        "direction; the net_* flags are then unused, and the field is empty outside the box).",
    )
    hash_levels: int = option(
        16, "Hash encoding: levels L, from the coarsest grid to the finest.", minimum=1
    )
    hash_features_per_level: int = option(
        2, "Hash encoding: features F per level (L F in all).", minimum=1
    )
    hash_log2_table_size: int = option(
        19,
        "Hash encoding: log2 of the rows T of a level's table; a level whose (N + 1)^3 "
        "vertices fit in T rows indexes them densely, finer ones hash into T rows.",
        minimum=1,
    )
    hash_coarsest_resolution: int = option(
        16,
        "Hash encoding: cells per side of the box at the coarsest level.",
        minimum=1,
    )
    hash_finest_resolution: int = option(
        1024,
        "Hash encoding: cells per side of the box at the finest level (the levels between "
        "grow geometrically). 1024: about one cell per pixel footprint of the full 800x800 "
        "Blender images, which put about 830 pixel footprints across [-1.5, 1.5] at the "
        "scene's centre; lower it for smaller images (about 2 cells per footprint: 512 at "
        "200x200). Instant-NGP takes 2048 times its box's scale.",
        minimum=1,
    )
    num_freqs_xyz: int = option(
        10, "Positional-encoding frequencies L for points (0: no PE).", minimum=0
    )
    num_freqs_dir: int = option(
        4, "Positional-encoding frequencies L for view directions.", minimum=0
    )
    viewdir_encoding: str = option(
        "positional",
        "How the network sees the view direction: 'positional' (the paper's, "
        "num_freqs_dir and include_input) or 'spherical_harmonics' (the 16 real spherical "
        "harmonics of degrees 0 to 3, Instant-NGP's).",
    )
    include_input: bool = option(True, "Keep the raw input beside its encoding (paper code).")
    use_viewdirs: bool = option(True, "Condition colour on the view direction.")
    net_depth: int = option(8, "Layers of the trunk MLP.", minimum=1)
    net_width: int = option(256, "Units per trunk layer.", minimum=1)
    skip_layer: int = option(
        4, "Trunk layer after which the encoded input is fed in again.", minimum=0
    )
    net_depth_viewdirs: int = option(1, "Layers of the view-direction branch.", minimum=0)
    net_width_viewdirs: int = option(128, "Units per view-direction layer.", minimum=1)
    mixed_precision: bool = option(
        False,
        "bfloat16 matmul operands and activations, float32 accumulation, parameters, "
        "rendering and loss (faster where bf16 matmuls are: recent CPUs, GPUs, TPUs).",
    )

    def check_network(self) -> None:
        """Raises ConfigError naming the flag when the encoding or network cannot work."""
        if not self.include_input and self.num_freqs_xyz == 0:
            raise ConfigError("--num_freqs_xyz=0 needs --include_input, or the MLP sees nothing.")
        if self.viewdir_encoding not in VIEWDIR_ENCODINGS:
            raise ConfigError(
                f"--viewdir_encoding must be one of {', '.join(VIEWDIR_ENCODINGS)}, got "
                f"{self.viewdir_encoding!r}."
            )
        if self.encoding not in ENCODINGS:
            raise ConfigError(
                f"--encoding must be one of {', '.join(ENCODINGS)}, got {self.encoding!r}."
            )
        if not 1 <= self.hash_log2_table_size <= 24:
            raise ConfigError(
                f"--hash_log2_table_size={self.hash_log2_table_size} is outside 1..24 (2^24 "
                "rows a level, the most Instant-NGP takes; 19 for NeRF)."
            )
        if self.hash_finest_resolution < self.hash_coarsest_resolution:
            raise ConfigError(
                f"--hash_finest_resolution={self.hash_finest_resolution} is below "
                f"--hash_coarsest_resolution={self.hash_coarsest_resolution}: the levels grow "
                "from the coarsest to the finest."
            )
