"""A live-viewer frame: what is rendered (a step's parameters, the panel's settings), its
render by model.render_image in bands of rows, and the image and depth a tab is sent."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import numpy as np

from jaxnerf.config import Config
from jaxnerf.export.images import depth_colors, to_uint8
from jaxnerf.nerf import model
from jaxnerf.viewer import browser_camera
from jaxnerf.viewer.browser_camera import Intrinsics, ViewCamera

# The panel's outputs.
MODES = ("RGB", "Depth", "Opacity")
# viser composites its scene against the background's depth in [0, 167] world units.
_EMPTY_DEPTH = 160.0


class Snapshot(NamedTuple):
    """What the viewer renders: a step's trained model (parameters, sampler state)."""

    step: int
    trained: model.TrainedModel


@dataclasses.dataclass(frozen=True)
class Settings:
    """The side panel's choices: output, frame rows, and sampler fields to override."""

    mode: str
    rows: int
    sampler: tuple[tuple[str, int], ...] = ()


class Frame(NamedTuple):
    """A frame sent to a tab: its camera, rows, whether full resolution, its pixels."""

    camera: ViewCamera
    rows: int
    full: bool
    image: np.ndarray


def render_frame(
    snapshot: Snapshot,
    camera: ViewCamera,
    rows: int,
    config: Config,
    training: Intrinsics,
    chunk: int,
    mesh=None,
    still_wanted=None,
) -> dict[str, np.ndarray] | None:
    """model.render_image of a frame `rows` pixels tall seen by the viewer camera.

    config: the run's config, with the panel's sampler overrides.
    still_wanted: None, or a function called between bands of rows; when it returns
      False the frame is abandoned (None is returned).
    Returns: render_image's outputs, each [height, width, ...].
    """
    rays = browser_camera.frame_rays(camera, rows, config, training)
    height, width = rays.origins.shape[:2]
    band = height if still_wanted is None else max(1, 4 * chunk // width)
    parts = []
    for start in range(0, height, band):
        if still_wanted is not None and not still_wanted():
            return None
        piece = jax.tree.map(lambda x, s=start: x[s : s + band], rays)
        parts.append(model.render_image(snapshot.trained, piece, config, chunk, mesh))
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def frame_image(rendered: dict[str, np.ndarray], mode: str, config: Config) -> np.ndarray:
    """[H, W, 3] uint8 of one output: RGB, depth colour-mapped from the run's near (dark
    blue) to its far (yellow) with empty space black, or opacity in grey."""
    if mode == "Depth":
        image = depth_colors(rendered["depth"], rendered["acc"], config.near, config.far)
    elif mode == "Opacity":
        image = np.repeat(rendered["acc"][..., None], 3, axis=-1)
    else:
        image = rendered["rgb"]
    # Rays behind an NDC camera's near plane have no defined colour.
    return to_uint8(np.nan_to_num(image))


def composite_depth(rendered: dict[str, np.ndarray], config: Config) -> np.ndarray | None:
    """[H, W] camera-space depth for viser to hide the frustums behind the scene; empty
    pixels far away. None for NDC runs, whose depths are not world distances."""
    if config.use_ndc:
        return None
    depth = np.nan_to_num(rendered["depth"], nan=_EMPTY_DEPTH)
    return np.where(rendered["acc"] > 0.5, np.minimum(depth, _EMPTY_DEPTH), _EMPTY_DEPTH)
