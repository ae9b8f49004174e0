"""The Flax networks of a field: the paper's MLP on the positional encoding and
Instant-NGP's small MLPs on the hash encoding (its table a parameter), their dense
layers with a hand-written backward pass, and their initialisation."""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxnerf.config import Config
from jaxnerf.nerf import contraction, encoding, hash_encoding

Params = Any


# Rows per block of the weight-gradient matmul (see _weight_gradient).
_WEIGHT_GRADIENT_BLOCKS = (1024, 512, 256, 128)


def _weight_gradient(x: jnp.ndarray, g: jnp.ndarray) -> jnp.ndarray:
    """x^T g for x [rows, d_in], g [rows, d_out], as float32 [d_in, d_out].

    In bfloat16, XLA:CPU runs this long contraction (thousands of rows) well below its
    bfloat16 matmul rate; cut into blocks of rows, contracted as a batch and summed,
    it runs nearer that rate. In float32 the blocks made the step slower, so float32
    keeps the plain product.
    """
    rows = x.shape[0]
    blocks = _WEIGHT_GRADIENT_BLOCKS if x.dtype == jnp.bfloat16 else ()
    block = next((b for b in blocks if rows % b == 0 and rows > b), None)
    if block is None:
        return jnp.matmul(x.T, g, preferred_element_type=jnp.float32)
    return jnp.einsum(
        "bri,bro->io",
        x.reshape(-1, block, x.shape[1]),
        g.reshape(-1, block, g.shape[1]),
        preferred_element_type=jnp.float32,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def dense_matmul(x: jnp.ndarray, kernel: jnp.ndarray, compute_dtype: Any) -> jnp.ndarray:
    """x [rows, d_in] @ kernel [d_in, d_out] on compute_dtype operands, float32 result.

    The same product as jnp.matmul, with a backward pass written for speed: the
    weight gradient in blocks (_weight_gradient), accumulated and returned in float32
    whatever the compute dtype (a bfloat16 gradient would lose the small updates).
    """
    return _dense_matmul_forward(x, kernel, compute_dtype)[0]


def _dense_matmul_forward(x, kernel, compute_dtype):
    x_c, kernel_c = x.astype(compute_dtype), kernel.astype(compute_dtype)
    out = jnp.matmul(x_c, kernel_c, preferred_element_type=jnp.float32)
    # The empty array carries x's dtype to the backward pass (its gradient's dtype).
    return out, (x_c, kernel_c, jnp.zeros((0,), x.dtype))


def _dense_matmul_backward(compute_dtype, residuals, g):
    x_c, kernel_c, x_dtype = residuals
    g_c = g.astype(compute_dtype)
    dx = jnp.matmul(g_c, kernel_c.T, preferred_element_type=jnp.float32).astype(x_dtype.dtype)
    return dx, _weight_gradient(x_c, g_c)


dense_matmul.defvjp(_dense_matmul_forward, _dense_matmul_backward)


class Dense(nn.Module):
    """A dense layer on the concatenation of its inputs, without building it.

    The kernel is [sum of the input widths, features] with Glorot-uniform
    initialisation (TF's Dense default, used by the paper's code) and the bias starts
    at 0, exactly as flax's nn.Dense on the concatenated input; each input meets its
    own rows of the kernel, which saves copying the concatenation (and, in the
    backward pass, its unused gradient).

    compute_dtype: the dtype of the matmul operands (bfloat16 for mixed precision);
      products accumulate in float32 and the float32 bias is added to a float32 result.
    """

    features: int
    use_bias: bool = True
    compute_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, *inputs: jnp.ndarray) -> jnp.ndarray:
        """inputs: arrays [..., d_i]. Returns [..., features] float32."""
        widths = [x.shape[-1] for x in inputs]
        kernel = self.param(
            "kernel", nn.initializers.glorot_uniform(), (sum(widths), self.features)
        )
        out, start = None, 0
        for x, width in zip(inputs, widths, strict=True):
            part = dense_matmul(x, kernel[start : start + width], self.compute_dtype)
            out, start = part if out is None else out + part, start + width
        if self.use_bias:
            out = out + self.param("bias", nn.initializers.zeros, (self.features,))
        return out


class NerfMLP(nn.Module):
    """Maps encoded points (and view directions) to raw colour and density.

    The paper's shape by default: net_depth ReLU layers of net_width with the input
    fed in again after layer skip_layer; a density head; then a net_width feature
    layer that meets the view direction in net_depth_viewdirs layers of
    net_width_viewdirs before the RGB head.

    compute_dtype: bfloat16 runs every matmul on bfloat16 operands (mixed precision:
      float32 parameters, accumulation and outputs); the hidden activations are kept
      in that dtype, which also halves what the backward pass stores and reads.
    """

    net_depth: int = 8
    net_width: int = 256
    skip_layer: int = 4
    net_depth_viewdirs: int = 1
    net_width_viewdirs: int = 128
    use_viewdirs: bool = True
    compute_dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        points_enc: jnp.ndarray,
        viewdirs_enc: jnp.ndarray | None,
        density_only: bool = False,
    ) -> tuple[jnp.ndarray, jnp.ndarray] | jnp.ndarray:
        """Evaluates the field at every sample of a batch of rays.

        points_enc: [batch, num_samples, dx] float32, encoded sample positions.
        viewdirs_enc: [batch, dd] float32, encoded unit view direction per ray, or
          None when use_viewdirs is off (or density_only).
        density_only: skip the colour branch (the occupancy grid's queries).
        Returns: raw_rgb [batch, num_samples, 3] and raw_density
          [batch, num_samples], float32, both before their activations; only
          raw_density with density_only.
        """
        dense = functools.partial(Dense, compute_dtype=self.compute_dtype)

        def relu(x: jnp.ndarray) -> jnp.ndarray:
            return nn.relu(x).astype(self.compute_dtype)

        batch, num_samples, _ = points_enc.shape
        inputs = points_enc.reshape(batch * num_samples, -1).astype(self.compute_dtype)
        layer_inputs = (inputs,)
        for i in range(self.net_depth):
            x = relu(dense(self.net_width, name=f"trunk_{i}")(*layer_inputs))
            # The skip feeds [encoded input, x] to the next layer (kernel rows in that order).
            skip = i == self.skip_layer and i < self.net_depth - 1
            layer_inputs = (inputs, x) if skip else (x,)
        raw_density = dense(1, name="density")(*layer_inputs)[..., 0]
        if density_only:
            return raw_density.reshape(batch, num_samples)
        if self.use_viewdirs:
            feature = dense(self.net_width, name="feature")(*layer_inputs)
            # Dense(concat([feature, dir])) split into two matmuls: the direction
            # half is computed once per ray, not once per sample, then broadcast.
            x = dense(self.net_width_viewdirs, name="viewdirs_0")(feature)
            dir_term = dense(self.net_width_viewdirs, use_bias=False, name="viewdirs_0_dir")(
                viewdirs_enc
            )
            x = x.reshape(batch, num_samples, -1) + dir_term[:, None, :]
            layer_inputs = (relu(x).reshape(batch * num_samples, -1),)
            for i in range(1, self.net_depth_viewdirs):
                layer_inputs = (relu(dense(self.net_width_viewdirs, name=f"viewdirs_{i}")(
                    *layer_inputs
                )),)  # fmt: skip
        raw_rgb = dense(3, name="rgb")(*layer_inputs)
        return raw_rgb.reshape(batch, num_samples, 3), raw_density.reshape(batch, num_samples)


# Instant-NGP's NeRF field behind the hash encoding: its MLPs' width, and the density
# MLP's outputs (the raw density first; the colour MLP reads all of them).
HASH_MLP_WIDTH = 64
HASH_DENSITY_OUTPUTS = 16
# The hash table starts uniform in [-this, this], as Instant-NGP's.
HASH_TABLE_INIT = 1e-4
# HashMLP's raw density outside its box: far below any density noise, so that the
# ReLU leaves none there.
OUTSIDE_RAW_DENSITY = -1e4


def hash_table_init(key: jax.Array, shape: tuple[int, ...], dtype: Any = jnp.float32):
    return jax.random.uniform(key, shape, dtype, -HASH_TABLE_INIT, HASH_TABLE_INIT)


class HashMLP(nn.Module):
    """Instant-NGP's NeRF field: hash-encoded points, a density MLP, a colour MLP.

    The points' encoding (hash_encoding, its table the parameter "hash_table" [entries,
    F] float32) feeds a density MLP of one ReLU layer of HASH_MLP_WIDTH and
    HASH_DENSITY_OUTPUTS linear outputs: the first is the raw density, as NerfMLP's
    density head; all of them, with the view direction, feed the colour MLP of two
    ReLU layers of HASH_MLP_WIDTH before the RGB head (Instant-NGP's NeRF network).
    The same interface as NerfMLP, but it takes the points themselves, not their
    encoding. The field is empty outside grid.box: there the raw density is
    OUTSIDE_RAW_DENSITY (no density after the ReLU, even with the training noise), as
    the occupancy sampler, which marches only inside its box, sees it; the encoding
    itself clamps such points to the box. Unlike Instant-NGP, which takes the exponential
    of the raw density, the density is the ReLU of every field here
    (volume_rendering.density_from_raw).

    compute_dtype: of the MLPs' matmul operands (as NerfMLP's); the encoding and its
      table stay float32.
    """

    grid: hash_encoding.HashGrid
    use_viewdirs: bool = True
    compute_dtype: Any = jnp.float32

    @nn.compact
    def __call__(
        self,
        points: jnp.ndarray,
        viewdirs_enc: jnp.ndarray | None,
        density_only: bool = False,
    ) -> tuple[jnp.ndarray, jnp.ndarray] | jnp.ndarray:
        """points: [batch, num_samples, 3] float32 sample positions (world or NDC).
        viewdirs_enc, density_only and the results: as NerfMLP's."""
        dense = functools.partial(Dense, compute_dtype=self.compute_dtype)

        def relu(x: jnp.ndarray) -> jnp.ndarray:
            return nn.relu(x).astype(self.compute_dtype)

        grid = self.grid
        table = self.param(
            "hash_table", hash_table_init, (grid.num_entries, grid.features_per_level)
        )
        batch, num_samples, _ = points.shape
        features = hash_encoding.hash_encoding(points.reshape(-1, 3), table, grid)
        x = relu(dense(HASH_MLP_WIDTH, name="density_0")(features.astype(self.compute_dtype)))
        outputs = dense(HASH_DENSITY_OUTPUTS, name="density_1")(x)
        inside = hash_encoding.inside_box(points, grid.box)
        raw_density = jnp.where(
            inside, outputs[:, 0].reshape(batch, num_samples), OUTSIDE_RAW_DENSITY
        )
        if density_only:
            return raw_density
        x = dense(HASH_MLP_WIDTH, name="color_0")(outputs.astype(self.compute_dtype))
        if self.use_viewdirs:  # The direction's term once per ray, as in NerfMLP.
            dir_term = dense(HASH_MLP_WIDTH, use_bias=False, name="color_0_dir")(viewdirs_enc)
            x = (x.reshape(batch, num_samples, -1) + dir_term[:, None, :]).reshape(
                batch * num_samples, -1
            )
        x = relu(dense(HASH_MLP_WIDTH, name="color_1")(relu(x)))
        raw_rgb = dense(3, name="rgb")(x)
        return raw_rgb.reshape(batch, num_samples, 3), raw_density


class DensityMLP(nn.Module):
    """A small density field: hash-encoded points, one ReLU layer of `width`, the raw
    density (the proposal sampler's proposal networks, mip-NeRF 360's and nerfacto's).

    The table is the parameter "hash_table" [entries, F], as HashMLP's (so that it gets
    the hash tables' Adam); points outside grid.box have OUTSIDE_RAW_DENSITY.
    """

    grid: hash_encoding.HashGrid
    width: int = 16

    @nn.compact
    def __call__(self, points: jnp.ndarray) -> jnp.ndarray:
        """points: [batch, num_samples, 3] float32. Returns: [batch, num_samples] raw
        density (before the ReLU)."""
        grid = self.grid
        table = self.param(
            "hash_table", hash_table_init, (grid.num_entries, grid.features_per_level)
        )
        batch, num_samples, _ = points.shape
        features = hash_encoding.hash_encoding(points.reshape(-1, 3), table, grid)
        x = nn.relu(Dense(self.width, name="density_0")(features))
        raw = Dense(1, name="density_1")(x)[:, 0].reshape(batch, num_samples)
        return jnp.where(hash_encoding.inside_box(points, grid.box), raw, OUTSIDE_RAW_DENSITY)


def hash_grid(config: Config) -> hash_encoding.HashGrid:
    """The hash encoding's layout from the hash_* flags, over config.grid_bounds."""
    return hash_encoding.make_grid(
        config.hash_levels,
        config.hash_features_per_level,
        config.hash_log2_table_size,
        config.hash_coarsest_resolution,
        config.hash_finest_resolution,
        config.grid_bounds,
    )


def make_mlp(config: Config) -> NerfMLP | HashMLP:
    compute_dtype = jnp.bfloat16 if config.mixed_precision else jnp.float32
    if config.encoding == "hash":
        return HashMLP(hash_grid(config), config.use_viewdirs, compute_dtype)
    return NerfMLP(
        net_depth=config.net_depth,
        net_width=config.net_width,
        skip_layer=config.skip_layer,
        net_depth_viewdirs=config.net_depth_viewdirs,
        net_width_viewdirs=config.net_width_viewdirs,
        use_viewdirs=config.use_viewdirs,
        compute_dtype=compute_dtype,
    )


def viewdir_inputs(viewdirs: jnp.ndarray, config: Config) -> jnp.ndarray:
    """The encoding [..., dd] float32 of unit view directions [..., 3] the network takes,
    by --viewdir_encoding: positional (num_freqs_dir) or spherical harmonics."""
    if config.viewdir_encoding == "spherical_harmonics":
        return encoding.spherical_harmonics(viewdirs)
    return encoding.positional_encoding(viewdirs, config.num_freqs_dir, config.include_input)


def point_inputs(points: jnp.ndarray, config: Config) -> jnp.ndarray:
    """What the network (make_mlp) takes for points [..., 3] float32: their positional
    encoding [..., dx], or with --encoding=hash the points themselves (HashMLP holds
    the table and encodes them); with --scene_contraction, of the contracted points
    (contraction.contract), so that every query of the field sees the space it learned."""
    if config.scene_contraction:
        points = contraction.contract(points, config.contraction_radius)
    if config.encoding == "hash":
        return points
    return encoding.positional_encoding(points, config.num_freqs_xyz, config.include_input)


def glorot_uniform_params(key: jax.Array, shapes: Any) -> Params:
    """Parameters of the shapes of `shapes` (a tree of ShapeDtypeStructs, as
    jax.eval_shape gives Flax's init): every 2-D kernel [fan_in, fan_out] drawn
    Glorot-uniform, U(-l, l) with l = sqrt(6 / (fan_in + fan_out)), the distribution
    of nn.initializers.glorot_uniform, and every bias 0.

    All kernels come from one uniform draw, sliced in the tree's order: Flax's init
    draws each kernel with its own threefry hash, and XLA:CPU compiles each apart, a
    cost paid at the start of every training run, evaluation and test that builds a
    network.
    """
    leaves, treedef = jax.tree_util.tree_flatten(shapes)
    kernel_sizes = [leaf.size if leaf.ndim == 2 else 0 for leaf in leaves]
    draws = jax.random.uniform(key, (sum(kernel_sizes),), jnp.float32, -1.0, 1.0)
    values, start = [], 0
    for leaf, size in zip(leaves, kernel_sizes, strict=True):
        if leaf.ndim == 2:
            limit = np.sqrt(6.0 / sum(leaf.shape))
            kernel = limit * draws[start : start + size].reshape(leaf.shape)
            values.append(kernel.astype(leaf.dtype))
        elif leaf.ndim == 1:
            values.append(jnp.zeros(leaf.shape, leaf.dtype))
        else:
            raise ValueError(f"no initialiser for a parameter of shape {leaf.shape}")
        start += size
    return jax.tree_util.tree_unflatten(treedef, values)


# One program instead of the dozens of one-operation programs Flax's init compiles
# when run op by op, each compiled apart.
@functools.partial(jax.jit, static_argnames=("config", "names"))
def init_networks(key: jax.Array, config: Config, names: tuple[str, ...]) -> Params:
    """Parameters of one network (make_mlp(config)) for each of `names` (at most two:
    the first drawn from the first half of key's split, the second from the other).

    config: a for_rendering() config (static). Returns: {name: parameters}.
    """
    mlp = make_mlp(config)
    points = point_inputs(jnp.zeros((1, 1, 3)), config)
    dirs = viewdir_inputs(jnp.zeros((1, 3)), config)
    # Flax's init only for the shapes (traced, never run); the values in one draw.
    shapes = jax.eval_shape(mlp.init, key, points, dirs)["params"]
    keys = jax.random.split(key)
    return {name: network_params(keys[i], shapes) for i, name in enumerate(names)}


def network_params(key: jax.Array, shapes: Any) -> Params:
    """glorot_uniform_params, and a hash table (HashMLP's) drawn as hash_table_init."""
    if "hash_table" not in shapes:
        return glorot_uniform_params(key, shapes)
    mlp_key, table_key = jax.random.split(key)
    layers = {name: shape for name, shape in shapes.items() if name != "hash_table"}
    params = glorot_uniform_params(mlp_key, layers)
    table = shapes["hash_table"]
    return {"hash_table": hash_table_init(table_key, table.shape, table.dtype), **params}
