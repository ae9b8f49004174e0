"""LPIPS (Zhang et al. 2018, *The Unreasonable Effectiveness of Deep Features as a
Perceptual Metric*), version 0.1, the perceptual distance NeRF papers report, in Flax.

The distance of two images, as the lpips package computes it:

1. Each [0, 1] image is mapped to [-1, 1], then shifted and scaled per channel
   (lpips' ScalingLayer: shift [-.030, -.088, -.188], scale [.458, .448, .450]).
2. An ImageNet backbone, torchvision's layers exactly, gives five feature maps:
   AlexNet's ReLU outputs after conv1..conv5, or VGG16's relu1_2, relu2_2, relu3_3,
   relu4_3 and relu5_3.
3. For each map: every pixel's channels are divided by their norm (plus 1e-10), the
   two images' normalised features are subtracted and squared, weighted per channel by
   lpips' learned non-negative "lin" weights (a 1x1 convolution without bias), summed
   over channels and averaged over the pixels.
4. The distance is the sum over the five maps: 0 for equal images, larger for images
   that look more different.

The weights come from torchvision's ImageNet checkpoint and lpips' weights/v0.1 file,
converted once into one .npz (`python -m jaxnerf.lpips_weights`, which uses
`convert`). Layout of that .npz: `backbone` (the name, a string), and for the
torchvision layer with index i (its `features.<i>`) `features_<i>/kernel`
([kh, kw, in, out], Flax's HWIO, from torch's OIHW) and `features_<i>/bias`, and
`lin_<k>` ([channels]) for the k-th feature map.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxnerf.errors import DataError

SHIFT = (-0.030, -0.088, -0.188)
SCALE = (0.458, 0.448, 0.450)
EPS = 1e-10
FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Backbone:
    """A backbone's layers, in torchvision's `features` order (index = position).

    layers: ("conv", in, out, kernel, stride, padding), ("relu",) or
      ("pool", kernel, stride), the first layers of torchvision's `features`.
    taps: the indices of the layers whose outputs are compared.
    """

    name: str
    layers: tuple[tuple, ...]
    taps: tuple[int, ...]
    torchvision_file: str
    linear_file: str

    def convs(self) -> list[tuple[int, tuple]]:
        return [(i, layer) for i, layer in enumerate(self.layers) if layer[0] == "conv"]

    def channels(self) -> list[int]:
        """The channel count of each tapped feature map."""
        count, out = 3, {}
        for i, layer in enumerate(self.layers):
            count = layer[2] if layer[0] == "conv" else count
            out[i] = count
        return [out[i] for i in self.taps]

    def min_side(self) -> int:
        """The smallest image side whose last feature map has at least one pixel."""
        side = 1
        while self.output_size(side) < 1:
            side += 1
        return side

    def output_size(self, size: int) -> int:
        """The side of the last feature map for an input side (< 1: too small)."""
        for layer in self.layers:
            if layer[0] == "conv":
                size = (size + 2 * layer[5] - layer[3]) // layer[4] + 1
            elif layer[0] == "pool":
                size = (size - layer[1]) // layer[2] + 1 if size >= layer[1] else 0
        return size


def _vgg16_layers() -> tuple[tuple, ...]:
    """torchvision.models.vgg16().features up to relu5_3."""
    layers, channels = [], 3
    for width in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M",
                  512, 512, 512):  # fmt: skip
        if width == "M":
            layers.append(("pool", 2, 2))
        else:
            layers += [("conv", channels, width, 3, 1, 1), ("relu",)]
            channels = width
    return tuple(layers)


# torchvision.models.alexnet().features up to its last ReLU.
# fmt: off
_ALEXNET_LAYERS = (
    ("conv", 3, 64, 11, 4, 2), ("relu",), ("pool", 3, 2),
    ("conv", 64, 192, 5, 1, 2), ("relu",), ("pool", 3, 2),
    ("conv", 192, 384, 3, 1, 1), ("relu",),
    ("conv", 384, 256, 3, 1, 1), ("relu",),
    ("conv", 256, 256, 3, 1, 1), ("relu",),
)
# fmt: on

BACKBONES = {
    "alex": Backbone(
        "alex",
        _ALEXNET_LAYERS,
        taps=(1, 4, 7, 9, 11),
        torchvision_file="alexnet-owt-7be5be79.pth",
        linear_file="alex.pth",
    ),
    "vgg": Backbone(
        "vgg",
        _vgg16_layers(),
        taps=(3, 8, 15, 22, 29),
        torchvision_file="vgg16-397923af.pth",
        linear_file="vgg.pth",
    ),
}


class LPIPSNetwork(nn.Module):
    """The LPIPS distance of image pairs: [N, H, W, 3] pairs in [0, 1] -> [N]."""

    backbone: str

    def features(self, images: list[jnp.ndarray]) -> list[list[jnp.ndarray]]:
        """The tapped feature maps of each batch of images, layer by layer.

        The batches go through the same layers separately (not concatenated), so that
        equal images give bit-equal features and a distance of exactly 0.
        """
        spec = BACKBONES[self.backbone]
        shift, scale = jnp.asarray(SHIFT), jnp.asarray(SCALE)
        xs = [(2.0 * x - 1.0 - shift) / scale for x in images]
        taps = []
        for i, layer in enumerate(spec.layers):
            if layer[0] == "conv":
                _, _, out, kernel, stride, pad = layer
                conv = nn.Conv(
                    out,
                    (kernel, kernel),
                    strides=(stride, stride),
                    padding=((pad, pad), (pad, pad)),
                    precision=jax.lax.Precision.HIGHEST,  # No TF32 on GPUs: a metric.
                    name=f"features_{i}",
                )
                xs = [conv(x) for x in xs]
            elif layer[0] == "relu":
                xs = [nn.relu(x) for x in xs]
            else:
                window, stride = (layer[1], layer[1]), (layer[2], layer[2])
                xs = [nn.max_pool(x, window, stride, "VALID") for x in xs]
            if i in spec.taps:
                taps.append(xs)
        return taps

    @nn.compact
    def __call__(self, image_a: jnp.ndarray, image_b: jnp.ndarray) -> jnp.ndarray:
        taps = self.features([image_a, image_b])
        channels = BACKBONES[self.backbone].channels()
        total = jnp.zeros(image_a.shape[0], jnp.float32)
        for k, (features, width) in enumerate(zip(taps, channels, strict=True)):
            weight = self.param(f"lin_{k}", nn.initializers.uniform(1.0 / width), (width,))
            unit = [f / (jnp.sqrt(jnp.sum(f**2, axis=-1, keepdims=True)) + EPS) for f in features]
            diff = (unit[0] - unit[1]) ** 2
            # Pixels whose features are equal differ by exactly 0 (XLA's fusions may round
            # the two normalisations apart by 1e-16): equal images are at distance 0.
            same = jnp.all(features[0] == features[1], axis=-1, keepdims=True)
            diff = jnp.where(same, 0.0, diff)
            # A weighted sum, not a dot: no TF32 on GPUs whatever the default precision.
            total = total + jnp.mean(jnp.sum(diff * weight, axis=-1), axis=(1, 2))
        return total


def backbone_of(params: Mapping) -> str:
    """The backbone whose layers params hold (from the names of its layers)."""
    names = set(params["params"])
    for name, spec in BACKBONES.items():
        expected = {f"features_{i}" for i, _ in spec.convs()}
        expected |= {f"lin_{k}" for k in range(len(spec.taps))}
        if names == expected:
            return name
    raise ValueError(f"LPIPS params hold layers {sorted(names)} of no known backbone.")


def _lpips(params: Mapping, image_a: jnp.ndarray, image_b: jnp.ndarray) -> jnp.ndarray:
    """The LPIPS distance of two images (a pure function; `lpips` is it jitted).

    params: the network's variables ({"params": ...}, from load_weights or init_params);
      the backbone is read from their layer names.
    image_a, image_b: [H, W, 3] or [N, H, W, 3] RGB in [0, 1] (AlexNet: H, W >= 31;
      VGG16: >= 16).
    Returns: [] (one pair) or [N] float32 distances.
    """
    backbone = backbone_of(params)
    a = jnp.asarray(image_a, jnp.float32)
    b = jnp.asarray(image_b, jnp.float32)
    if a.shape != b.shape or a.ndim not in (3, 4) or a.shape[-1] != 3:
        raise ValueError(
            f"LPIPS compares two [H, W, 3] or [N, H, W, 3] images; got {a.shape} and {b.shape}."
        )
    spec = BACKBONES[backbone]
    if min(spec.output_size(a.shape[-3]), spec.output_size(a.shape[-2])) < 1:
        raise ValueError(
            f"Images of {a.shape[-3]}x{a.shape[-2]} are too small for LPIPS {backbone}."
        )
    single = a.ndim == 3
    if single:
        a, b = a[None], b[None]
    distance = LPIPSNetwork(backbone).apply(params, a, b)
    return distance[0] if single else distance


lpips = jax.jit(_lpips)


def init_params(backbone: str, seed: int = 0) -> dict[str, Any]:
    """Random variables of a backbone's network (for tests; real ones: load_weights)."""
    zeros = jnp.zeros((1, 64, 64, 3), jnp.float32)
    return LPIPSNetwork(backbone).init(jax.random.PRNGKey(seed), zeros, zeros)


def params_from_arrays(arrays: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The network's variables from the .npz layout (the module docstring)."""
    params: dict[str, Any] = {}
    for key, value in arrays.items():
        if key.startswith("features_"):
            layer, leaf = key.split("/")
            params.setdefault(layer, {})[leaf] = jnp.asarray(value, jnp.float32)
        elif key.startswith("lin_"):
            params[key] = jnp.asarray(value, jnp.float32)
    return {"params": params}


def _expected_arrays(spec: Backbone) -> dict[str, tuple[int, ...]]:
    shapes = {}
    for i, (_, cin, cout, kernel, _, _) in spec.convs():
        shapes[f"features_{i}/kernel"] = (kernel, kernel, cin, cout)
        shapes[f"features_{i}/bias"] = (cout,)
    for k, width in enumerate(spec.channels()):
        shapes[f"lin_{k}"] = (width,)
    return shapes


def _take(state: Mapping, key: str, shape: tuple[int, ...], name: str, hint: str) -> np.ndarray:
    if key not in state:
        present = ", ".join(list(state)[:6]) + (", ..." if len(state) > 6 else "")
        raise DataError(f"{name} has no {key} (it holds {present}); {hint}")
    value = np.asarray(state[key])
    if value.shape != shape:
        raise DataError(f"{name}'s {key} has shape {value.shape}, expected {shape}; {hint}")
    return value.astype(np.float32)


def torchvision_keys(backbone: str) -> list[str]:
    """The entries of torchvision's checkpoint that LPIPS uses (the convolutions)."""
    return [f"features.{i}.{leaf}" for i, _ in BACKBONES[backbone].convs() for leaf in
            ("weight", "bias")]  # fmt: skip


def convert(
    backbone: str,
    torchvision_state: Mapping[str, np.ndarray],
    linear_state: Mapping[str, np.ndarray],
    torchvision_name: str = "the torchvision checkpoint",
    linear_name: str = "the lpips weights",
) -> dict[str, np.ndarray]:
    """The .npz arrays from torchvision's state dict and lpips' v0.1 state dict.

    torchvision_state: `features.<i>.weight` [out, in, kh, kw] and `.bias` [out] (the
      ImageNet checkpoint, e.g. alexnet-owt-7be5be79.pth, as torch_files reads it).
    linear_state: `lin<k>.model.1.weight` [1, channels, 1, 1] (lpips' weights/v0.1).
    Raises DataError naming the state dict (its file) on a missing or misshapen entry.
    """
    if backbone not in BACKBONES:
        raise DataError(f"Unknown LPIPS backbone {backbone!r}; known: {sorted(BACKBONES)}.")
    spec = BACKBONES[backbone]
    out = {"backbone": np.array(backbone), "format_version": np.array(FORMAT_VERSION)}
    hint = f"--backbone={backbone} expects torchvision's {spec.torchvision_file}."
    for i, (_, cin, cout, kernel, _, _) in spec.convs():
        weight = _take(torchvision_state, f"features.{i}.weight", (cout, cin, kernel, kernel),
                       torchvision_name, hint)  # fmt: skip
        out[f"features_{i}/kernel"] = np.ascontiguousarray(weight.transpose(2, 3, 1, 0))
        out[f"features_{i}/bias"] = _take(
            torchvision_state, f"features.{i}.bias", (cout,), torchvision_name, hint
        )
    hint = f"--backbone={backbone} expects lpips' weights/v0.1/{spec.linear_file}."
    for k, width in enumerate(spec.channels()):
        key = f"lin{k}.model.1.weight"
        if key not in linear_state and f"lin{k}.model.0.weight" in linear_state:
            key = f"lin{k}.model.0.weight"  # Saved without the dropout layer.
        weight = _take(linear_state, key, (1, width, 1, 1), linear_name, hint)
        out[f"lin_{k}"] = weight.reshape(width)
    return out


def save_weights(path: str | pathlib.Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Writes convert's arrays as an .npz (atomically: a temporary file, renamed)."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as file:
        np.savez(file, **arrays)
    tmp.replace(path)


def load_weights(path: str | pathlib.Path) -> tuple[str, dict[str, Any]]:
    """(backbone name, network variables) from an .npz that lpips_weights wrote."""
    path = pathlib.Path(path)
    how = "write one with python -m jaxnerf.lpips_weights (see docs/evaluation.md)."
    if not path.is_file():
        raise DataError(f"LPIPS weights {path} do not exist; {how}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except Exception as e:  # Not a zip, damaged members, pickled objects.
        raise DataError(f"LPIPS weights {path} are not a readable .npz ({e}); {how}") from e
    backbone = str(arrays.get("backbone", ""))
    if backbone not in BACKBONES:
        raise DataError(f"LPIPS weights {path} name no known backbone ({backbone!r}); {how}")
    for key, shape in _expected_arrays(BACKBONES[backbone]).items():
        if key not in arrays or arrays[key].shape != shape:
            found = arrays[key].shape if key in arrays else "nothing"
            raise DataError(
                f"LPIPS weights {path}: {key} should have shape {shape}, found {found}; {how}"
            )
    return backbone, params_from_arrays(arrays)
