"""The one config object: a frozen dataclass built from absl flags, saved as JSON.

Every training option is a field here with its help text; `define_flags` turns the
fields into absl flags, so the flags, the saved `config.json` and the object passed
into jitted code can never drift apart. The dataclass is hashable, so it can be a
static argument of `jax.jit`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from typing import Any

from jaxnerf.errors import ConfigError

# The values of --lr_schedule and --matmul_precision.
LR_SCHEDULES = ("log_linear", "exponential_original")
MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")
# The values of --encoding and --viewdir_encoding.
ENCODINGS = ("positional", "hash")
VIEWDIR_ENCODINGS = ("positional", "spherical_harmonics")


# The values of _field's resume rule.
RESUME_RULES = ("refused", "safe")


# The samplers --sampler names (jaxnerf/nerf/samplers/ holds them: a layout test keeps
# the two lists the same), those that train on random backgrounds and those that
# sample contracted space.
SAMPLER_NAMES = ("hierarchical", "occupancy", "proposal")
RANDOM_BACKGROUND_SAMPLERS = ("occupancy", "proposal")
CONTRACTING_SAMPLERS = ("occupancy", "proposal")


def _field(
    default: Any,
    help_text: str,
    *,
    resume: str = "refused",
    compiled: bool = True,
    train_step_only: bool = False,
    compared_on_resume: bool = True,
    minimum: int | None = None,
) -> Any:
    """A Config field: its default, its flag's help text and the rules that hold for it.

    The defaults are the common case, a setting of what is trained; the field sets below
    Config (SAFE_TO_CHANGE_ON_RESUME and the others) are read off these, so a new field
    states its rules where it is declared.
    resume: 'safe' where a resumed run may change it with --allow_config_change (where
      files are, how long to train, how often to log or save, the fault guards); else
      'refused'.
    compiled: False where jitted code never reads it: for_compile() resets it, so that
      changing it compiles nothing anew.
    train_step_only: only the train step reads it (how it draws, schedules and budgets):
      for_rendering() resets it, so that runs differing only in such fields share their
      compiled render and initialisation programs.
    compared_on_resume: False where resuming does not compare the saved value at all
      (the run folder itself, permissions and process flags of one command, the viewer).
    minimum: the least value validate() accepts (1: a count or size that must be
      positive, 0: one that may be zero); None where no such bound holds.
    """
    rules = {
        "help": help_text,
        "resume": resume,
        "compiled": compiled,
        "train_step_only": train_step_only,
        "compared_on_resume": compared_on_resume,
        "minimum": minimum,
    }
    return dataclasses.field(default=default, metadata=rules)


@dataclasses.dataclass(frozen=True)
class Config:
    """All options of a run. Defaults are the paper's Blender setup."""

    # Data.
    dataset: str = _field(
        "blender",
        "Dataset format: 'blender' (nerf_synthetic), 'llff' or 'deepvoxels' (the DeepVoxels "
        "scenes, the paper's Diffuse Synthetic 360).",
    )
    data_dir: str = _field(
        "",
        "Scene folder. Empty: the built-in procedural scene and demo preset.",
        resume="safe",
        compiled=False,
    )
    # Not compared on resume: the saved config is the one found in train_dir, wherever
    # the folder now is.
    train_dir: str = _field(
        "",
        "Run folder for checkpoints, logs and config. Empty: a fresh one.",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    factor: int = _field(1, "Integer image downsampling factor (area averaging).", minimum=1)
    image_width: int = _field(
        0,
        "Train and evaluate at this image width in pixels, whatever the copy of the data: "
        "the height follows the aspect, and the integer downsampling factor is the data's "
        "own width over this (LLFF: its capture size in poses_bounds.npy, read from "
        "images_N/ where that folder exists). 0: --factor decides.",
        minimum=0,
    )
    white_background: bool = _field(True, "Composite RGBA images (and renders) on white.")
    near: float = _field(
        2.0,
        "Near bound of the samples along each ray. Unset with --dataset=deepvoxels: the mean "
        "distance of the train cameras from the origin minus 1 (the NeRF code's rule).",
    )
    far: float = _field(
        6.0,
        "Far bound of the samples along each ray. Unset with --dataset=deepvoxels: that "
        "distance plus 1.",
    )
    pixel_centers: bool = _field(False, "Cast rays through pixel centres (paper code: corners).")
    ndc: bool = _field(True, "LLFF: sample in normalized device coordinates (near 0, far 1).")
    llff_hold: int = _field(8, "LLFF: every N-th image is held out for test.", minimum=0)
    spherify: bool = _field(False, "LLFF: recentre a 360-degree capture (turns NDC off).")
    num_train_images: int = _field(
        0,
        "Train on N of the training images (0: all; the paper's Table 2 uses 25 and 50): "
        "image i of the N is number round(i (total - 1) / (N - 1)), halves up, of the "
        "split in file order, so the first and last are always in.",
        minimum=0,
    )
    # Sampling.
    batch_size: int = _field(
        4096,
        "Rays per training step, drawn from all training images.",
        train_step_only=True,
        minimum=1,
    )
    num_coarse_samples: int = _field(
        64, "Stratified samples per ray for the coarse network.", minimum=1
    )
    num_fine_samples: int = _field(
        128,
        "Importance samples per ray for the fine network (0: none).",
        minimum=0,
    )
    lindisp: bool = _field(False, "Space the stratified samples linearly in disparity.")
    density_noise: float = _field(
        0.0, "Std of Gaussian noise on raw density while training.", train_step_only=True
    )
    # The occupancy sampler (see jaxnerf/nerf/occupancy_grid.py and jaxnerf/nerf/ray_marching.py).
    sampler: str = _field(
        "hierarchical",
        "'hierarchical': the paper's coarse and fine networks on stratified and importance "
        "samples. 'occupancy': one network on uniform steps through an occupancy grid that "
        "skips empty space (the num_*_samples flags are then unused). 'proposal': small "
        "proposal density networks place the samples of one network (mip-NeRF 360's, "
        "nerfacto's), the proposal_* flags.",
    )
    # The proposal sampler (jaxnerf/nerf/samplers/proposal.py) and scene contraction.
    proposal_levels: int = _field(
        1, "Proposal sampler: proposal networks, one after the other (1 or 2).", minimum=1
    )
    proposal_samples: int = _field(
        64, "Proposal sampler: samples each proposal network is evaluated at.", minimum=1
    )
    final_samples: int = _field(
        32, "Proposal sampler: samples the final network is evaluated at.", minimum=1
    )
    background_far: float = _field(
        0.0,
        "Proposal sampler: the farthest distance sampled. Above --far, the samples cover "
        "[near, far] linearly and (far, background_far] linearly in disparity, each half "
        "of the first proposal's samples (a background far behind the object); 0: only "
        "[near, far].",
    )
    scene_contraction: bool = _field(
        False,
        "Contract space beyond --contraction_radius into a ball of radius 2 before the "
        "network sees a point (mip-NeRF 360): a background at any distance fits the hash "
        "encoding (and the occupancy grid), whose box becomes [-2, 2]^3. Needs "
        "--sampler=proposal or --sampler=occupancy (which then marches to --background_far).",
    )
    contraction_radius: float = _field(
        2.0, "Scene contraction: the world radius left as it is (mapped to the unit ball)."
    )
    interlevel_loss_weight: float = _field(
        1.0,
        "Proposal sampler: weight of mip-NeRF 360's interlevel loss, which trains the "
        "proposal networks to bound the final network's weights.",
        train_step_only=True,
    )
    proposal_anneal_steps: int = _field(
        0,
        "Proposal sampler: over the first N steps the proposal histograms are raised to a "
        "power rising from 0 (uniform: the final samples spread along the whole ray) to 1 "
        "(nerfacto's annealing, slope 10); 0: off.",
        minimum=0,
        train_step_only=True,
    )
    distortion_loss_weight: float = _field(
        0.0,
        "Proposal sampler: weight of mip-NeRF 360's distortion loss on the final weights "
        "(0: none; nerfacto uses 0.002).",
        train_step_only=True,
    )
    grid_resolution: int = _field(128, "Occupancy grid cells per side of the box.", minimum=1)
    grid_box: str = _field(
        "",
        "Occupancy grid box, and the box the hash encoding covers (--encoding=hash, either "
        "sampler): 'x0,y0,z0,x1,y1,z1', or r for [-r, r]^3. Empty: [-1.5, 1.5]^3 "
        "for Blender scenes; with NDC rays (LLFF) [-1.5, 1.5]^2 x [-1, 1], the NDC depth "
        "range and room for the rays of cameras beside the reference one, which leave "
        "the NDC cube's sides; the cube [-1, 1]^3 for spherified LLFF and DeepVoxels "
        "(around the unit ball their near/far rules assume).",
    )
    grid_update_every: int = _field(
        16,
        "Training steps between occupancy grid updates.",
        train_step_only=True,
        minimum=1,
    )
    grid_update_cells: int = _field(
        0,
        "Cells the density network visits per grid update (0: an eighth of the grid).",
        train_step_only=True,
        minimum=0,
    )
    grid_update_occupied_cells: int = _field(
        0,
        "Cells among the occupied ones each grid update visits besides those of "
        "--grid_update_cells, so occupied cells are pruned sooner once empty.",
        train_step_only=True,
        minimum=0,
    )
    grid_warmup_steps: int = _field(
        256,
        "First steps in which every cell counts as occupied; the grid's first update, "
        "after them, visits every cell.",
        train_step_only=True,
        minimum=0,
    )
    grid_decay: float = _field(
        0.95,
        "Each visit keeps max(decay * old density, new density) in a cell.",
        train_step_only=True,
    )
    grid_threshold: float = _field(
        0.01,
        "A cell is occupied when the opacity of one march step through it, 1 - exp(-sigma "
        "step), exceeds this (or the grid's mean opacity, if lower).",
    )
    march_steps: int = _field(
        512,
        "Occupancy sampler: march steps along the box diagonal (step = diagonal / this).",
        minimum=1,
    )
    samples_per_ray: int = _field(
        32,
        "Occupancy sampler: network evaluations per ray of a training batch, on average; "
        "batch_size * this is the step's fixed sample budget, and rays whose samples do not "
        "fit drop out of that step's loss (a dynamic batch with static shapes).",
        train_step_only=True,
        minimum=1,
    )
    cull_samples_per_ray: int = _field(
        0,
        "Occupancy sampler, training: first run the density network (no gradient) on up to "
        "this many kept steps per ray of the batch on average, and drop the steps behind "
        "which less than 1e-4 of the light gets through before the training pass "
        "(0: no such pass). Rays whose steps do not fit this budget sit the step out.",
        train_step_only=True,
        minimum=0,
    )
    max_samples_per_ray: int = _field(
        0,
        "Occupancy sampler, training: a ray with more kept steps than this keeps every s-th "
        "of them (s = ceil(kept / this), from a random first one), each standing for s "
        "steps, so that rays through a still foggy grid fit the budget at a coarser "
        "quadrature (0: never thinned). Rendering always takes every step.",
        train_step_only=True,
        minimum=0,
    )
    render_max_samples_per_ray: int = _field(
        0,
        "Occupancy sampler, rendering: a ray with more kept steps than this keeps every "
        "s-th of them (the middle of each stride), as --max_samples_per_ray thins a "
        "training ray (0: every step). With the grid held all-occupied, the same "
        "evaluations per ray as training, none concentrated on surfaces.",
        minimum=0,
    )
    # Safe on resume: pieces of the network's evaluation are the same samples at other
    # float rounding.
    train_piece_samples: int = _field(
        0,
        "Occupancy sampler, training with packed compaction: the network evaluates the "
        "step's budget this many samples at a time and skips the pieces past its last "
        "used slot, forward and backward (0: the whole budget in one call).",
        resume="safe",
        train_step_only=True,
        minimum=0,
    )
    compaction: str = _field(
        "packed",
        "Occupancy sampler, training: 'packed' (the kept samples of the batch packed into "
        "one budget, rays with none cost nothing) or 'per_ray' (the first samples_per_ray "
        "kept samples of each ray).",
        train_step_only=True,
    )
    random_background: bool = _field(
        False,
        "Occupancy and proposal samplers: composite each training ray's pixel (by its "
        "alpha, 1 where the image has none) and its render on a random colour, so that "
        "empty space must be transparent, not white, and opaque pixels must end opaque.",
    )
    # Encoding and network.
    encoding: str = _field(
        "positional",
        "How the network sees a point: 'positional' (the paper's sines and cosines, "
        "num_freqs_xyz, into the net_depth x net_width MLP) or 'hash' (Instant-NGP's "
        "multiresolution hash encoding of the --grid_box box, the hash_* flags, into a "
        "density MLP of one 64-wide hidden layer and 16 outputs, the first the raw density, "
        "and a colour MLP of two 64-wide layers on those 16 and the encoded view "
        "direction; the net_* flags are then unused, and the field is empty outside the box).",
    )
    hash_levels: int = _field(
        16, "Hash encoding: levels L, from the coarsest grid to the finest.", minimum=1
    )
    hash_features_per_level: int = _field(
        2, "Hash encoding: features F per level (L F in all).", minimum=1
    )
    hash_log2_table_size: int = _field(
        19,
        "Hash encoding: log2 of the rows T of a level's table; a level whose (N + 1)^3 "
        "vertices fit in T rows indexes them densely, finer ones hash into T rows.",
        minimum=1,
    )
    hash_coarsest_resolution: int = _field(
        16,
        "Hash encoding: cells per side of the box at the coarsest level.",
        minimum=1,
    )
    hash_finest_resolution: int = _field(
        1024,
        "Hash encoding: cells per side of the box at the finest level (the levels between "
        "grow geometrically). 1024: about one cell per pixel footprint of the full 800x800 "
        "Blender images, which put about 830 pixel footprints across [-1.5, 1.5] at the "
        "scene's centre; lower it for smaller images (about 2 cells per footprint: 512 at "
        "200x200). Instant-NGP takes 2048 times its box's scale.",
        minimum=1,
    )
    hash_lr_mult: float = _field(
        1.0,
        "Hash encoding: the table's learning rate over the MLP's (the same schedule).",
        train_step_only=True,
    )
    hash_adam_beta1: float = _field(
        0.9, "Hash encoding: Adam's beta1 for the table (Instant-NGP's).", train_step_only=True
    )
    hash_adam_beta2: float = _field(
        0.99, "Hash encoding: Adam's beta2 for the table (Instant-NGP's).", train_step_only=True
    )
    hash_adam_eps: float = _field(
        1e-15,
        "Hash encoding: Adam's epsilon for the table (Instant-NGP's: its entries' gradients "
        "are sparse and small).",
        train_step_only=True,
    )
    # Not train-step-only: the optimizer's state has one more (empty) part when it is on,
    # which init_state must build.
    hash_mlp_l2: float = _field(
        0.0,
        "Hash encoding: L2 regularisation of the MLPs' kernels (not their biases, not the "
        "table), added to their gradient before Adam (Instant-NGP's: 1e-6; 0: none).",
    )
    num_freqs_xyz: int = _field(
        10, "Positional-encoding frequencies L for points (0: no PE).", minimum=0
    )
    num_freqs_dir: int = _field(
        4, "Positional-encoding frequencies L for view directions.", minimum=0
    )
    viewdir_encoding: str = _field(
        "positional",
        "How the network sees the view direction: 'positional' (the paper's, "
        "num_freqs_dir and include_input) or 'spherical_harmonics' (the 16 real spherical "
        "harmonics of degrees 0 to 3, Instant-NGP's).",
    )
    include_input: bool = _field(True, "Keep the raw input beside its encoding (paper code).")
    use_viewdirs: bool = _field(True, "Condition colour on the view direction.")
    net_depth: int = _field(8, "Layers of the trunk MLP.", minimum=1)
    net_width: int = _field(256, "Units per trunk layer.", minimum=1)
    skip_layer: int = _field(
        4, "Trunk layer after which the encoded input is fed in again.", minimum=0
    )
    net_depth_viewdirs: int = _field(1, "Layers of the view-direction branch.", minimum=0)
    net_width_viewdirs: int = _field(128, "Units per view-direction layer.", minimum=1)
    mixed_precision: bool = _field(
        False,
        "bfloat16 matmul operands and activations, float32 accumulation, parameters, "
        "rendering and loss (faster where bf16 matmuls are: recent CPUs, GPUs, TPUs).",
    )
    # Safe on resume: how rays are grouped changes only the order of float sums, not the
    # result (jaxnerf.train refuses it with the occupancy sampler, whose groups share the
    # sample budget).
    group_rays: int = _field(
        0,
        "Rays evaluated together within a train step or render chunk; the batch runs group "
        "by group (gradients summed), so activations stay in cache and memory stays "
        "bounded. 0: about 12288 samples per group on a CPU, the whole batch elsewhere.",
        resume="safe",
        minimum=0,
    )
    # Optimisation.
    lr_init: float = _field(
        5e-4, "Initial learning rate (log-linear decay to lr_final).", train_step_only=True
    )
    lr_final: float = _field(5e-6, "Learning rate at max_steps.", train_step_only=True)
    lr_warmup_steps: int = _field(
        0,
        "Steps of warm-up from lr_warmup_mult * lr (0: none).",
        train_step_only=True,
        minimum=0,
    )
    lr_warmup_mult: float = _field(
        0.01, "Learning-rate multiplier at the start of warm-up.", train_step_only=True
    )
    lr_schedule: str = _field(
        "log_linear",
        "'log_linear': lr_init to lr_final, log-linearly over max_steps (JaxNeRF's). "
        "'exponential_original': lr_init * 0.1^(step / lr_decay_steps), the original NeRF "
        "code's (bmild/nerf; lr_final is then unused). The warm-up applies to either.",
        train_step_only=True,
    )
    lr_decay_steps: int = _field(
        250000,
        "exponential_original: steps over which the rate falls tenfold (the code's 1000 * "
        "lrate_decay: 500000 on Blender scenes, 250000 on LLFF, 200000 on DeepVoxels).",
        train_step_only=True,
    )
    adam_eps: float = _field(
        1e-8,
        "Adam's epsilon (optax's default; the NeRF paper and code, Keras' Adam: 1e-7).",
        train_step_only=True,
    )
    matmul_precision: str = _field(
        "default",
        "Precision of float32 matmuls on GPUs and TPUs, set at the start of training "
        "(jax_default_matmul_precision): 'default' (jax's: TF32 on Ampere and newer NVIDIA "
        "GPUs, bfloat16 on TPUs), 'float32' (the original code's, on a V100), "
        "'tensorfloat32' or 'bfloat16'. No effect on CPUs, which multiply float32 in float32.",
    )
    max_steps: int = _field(
        300000, "Training steps.", resume="safe", train_step_only=True, minimum=1
    )
    seed: int = _field(
        0,
        "Seed for initialisation and every random draw of training.",
        train_step_only=True,
        minimum=0,
    )
    # Not compiled: the central-crop rays reach the train step as an index array.
    precrop_steps: int = _field(
        0,
        "First steps drawing rays only from the image centres (the paper's code: 0; "
        "nerf-pytorch's Blender configs: 500).",
        compiled=False,
        minimum=0,
    )
    precrop_fraction: float = _field(
        0.5,
        "Side of the central crop of --precrop_steps, as a fraction of the image side.",
        compiled=False,
    )
    # Run management.
    print_every: int = _field(
        100,
        "Steps between progress lines and metrics.jsonl rows.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    checkpoint_every: int = _field(
        5000,
        "Steps between checkpoints.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    keep_checkpoints: int = _field(
        3,
        "Newest checkpoints kept on disk.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    max_nonfinite_steps: int = _field(
        10,
        "Consecutive skipped steps with a non-finite loss before training stops.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    blank_check_steps: int = _field(
        2000,
        "Early steps watched for a blank render (opacity ~0 or ~1 on every ray; 0: off).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    blank_patience: int = _field(
        100,
        "Blank steps in a row that count as a collapse.",
        resume="safe",
        compiled=False,
        minimum=1,
    )
    blank_restarts: int = _field(
        0,
        "On a collapse, restart from step 0 with the next seed, at most this often (0: warn).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    # Not compared on resume: a permission of one command.
    allow_config_change: bool = _field(
        False,
        "Resume although safe fields (max_steps, intervals, data_dir...) changed.",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    chunk: int = _field(
        0,
        "Rays per rendering chunk at evaluation (0: chosen from the free memory).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    eval_at_end: bool = _field(
        False, "Evaluate on the test split when training ends.", resume="safe", compiled=False
    )
    eval_max_images: int = _field(
        0,
        "Test images evaluated by eval_at_end (0: all).",
        resume="safe",
        compiled=False,
        minimum=0,
    )
    # Looking at training (docs/looking.md, "TensorBoard and validation renders"): what training
    # shows of itself, not what it trains. The viewer is not even compared on resume: it
    # is what this command shows of the run.
    tensorboard: bool = _field(
        False,
        "Also write TensorBoard event files to train_dir/tensorboard/ (the progress rows, "
        "validation renders and eval_at_end's means), with tensorboardX: pip install -e "
        "'.[tensorboard]'.",
        resume="safe",
        compiled=False,
    )
    val_every: int = _field(
        0,
        "Steps between renders of the validation view (the first val image, at 1/val_factor "
        "of the training size) to train_dir/val/step_XXXXXX.png (truth | render | depth) "
        "with a val_psnr row in metrics.jsonl (0: none).",
        resume="safe",
        compiled=False,
    )
    val_factor: int = _field(
        2,
        "The validation view is rendered this many times smaller than the training images.",
        resume="safe",
        compiled=False,
    )
    viewer: bool = _field(
        False,
        "Serve the live 3D viewer of the current parameters beside training on "
        "http://127.0.0.1:<viewer_port>/ (viser: pip install -e '.[viewer]'; docs/looking.md). "
        "It renders quarter-size frames only while a browser looks, in at most a tenth of the "
        "time; a browser on the training machine also spends its cores on WebGL "
        "(python -m experiments.viewer_overhead measures the cost).",
        compiled=False,
        compared_on_resume=False,
    )
    viewer_port: int = _field(
        8080, "Port of --viewer's server.", compiled=False, compared_on_resume=False
    )
    # Several hosts (docs/training.md, "Several devices and hosts"): where the processes meet, not
    # what they compute: the global batch is the same whatever the process count (see
    # jaxnerf/training/ray_store.py), and each process has its own --process_id.
    coordinator_address: str = _field(
        "",
        "host:port of process 0 for a multi-process run (empty: one process; 'auto': "
        "detect the cluster, e.g. SLURM or Open MPI).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    num_processes: int = _field(
        0,
        "Processes of a multi-process run (0: from the cluster).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )
    process_id: int = _field(
        -1,
        "This process's index, 0..num_processes-1 (-1: from the cluster).",
        resume="safe",
        compiled=False,
        compared_on_resume=False,
    )

    def validate(self) -> Config:
        """Raises ConfigError naming the flag when a value is out of range."""
        for field in dataclasses.fields(self):
            least, value = field.metadata.get("minimum"), getattr(self, field.name)
            if least is not None and value < least:
                what = "a positive integer" if least == 1 else f">= {least}"
                raise ConfigError(f"--{field.name} must be {what}, got {value}.")
        if self.image_width and self.factor != 1:
            raise ConfigError(
                f"--image_width={self.image_width} and --factor={self.factor} both set the "
                "image size; give one (--image_width means the same pixels on any copy)."
            )
        if self.dataset not in ("blender", "llff", "deepvoxels"):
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
        if self.lindisp and self.near <= 0:
            raise ConfigError("--lindisp needs --near > 0 (disparity 1/near must be finite).")
        if self.num_coarse_samples < 2 and self.num_fine_samples > 0:
            raise ConfigError("Hierarchical sampling needs --num_coarse_samples >= 2.")
        if self.num_fine_samples > 0 and self.num_coarse_samples < 3:
            raise ConfigError("--num_fine_samples > 0 needs --num_coarse_samples >= 3.")
        if not self.include_input and self.num_freqs_xyz == 0:
            raise ConfigError("--num_freqs_xyz=0 needs --include_input, or the MLP sees nothing.")
        if not (self.lr_init > 0 and self.lr_final > 0):
            raise ConfigError("--lr_init and --lr_final must be positive.")
        if not 0 < self.precrop_fraction <= 1:
            raise ConfigError(f"--precrop_fraction must be in (0, 1], got {self.precrop_fraction}.")
        if self.density_noise < 0:
            raise ConfigError(f"--density_noise must be >= 0, got {self.density_noise}.")
        self._validate_schedule()
        self._validate_occupancy()
        self._validate_encoding()
        self._validate_processes()
        self._validate_monitoring()
        return self

    def _validate_monitoring(self) -> None:
        if self.val_every < 0:
            raise ConfigError(
                f"--val_every must be >= 0 (0: no validation renders), got {self.val_every}."
            )
        if self.val_factor <= 0:
            raise ConfigError(f"--val_factor must be a positive integer, got {self.val_factor}.")

    def _validate_schedule(self) -> None:
        if self.lr_schedule not in LR_SCHEDULES:
            raise ConfigError(
                f"--lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}."
            )
        if self.lr_decay_steps <= 0:
            raise ConfigError(
                f"--lr_decay_steps must be a positive integer, got {self.lr_decay_steps}."
            )
        if not self.adam_eps > 0:
            raise ConfigError(f"--adam_eps must be positive, got {self.adam_eps}.")
        if self.matmul_precision not in MATMUL_PRECISIONS:
            raise ConfigError(
                f"--matmul_precision must be one of {', '.join(MATMUL_PRECISIONS)}, got "
                f"{self.matmul_precision!r}."
            )

    def _validate_occupancy(self) -> None:
        if self.sampler not in SAMPLER_NAMES:
            names = ", ".join(repr(n) for n in SAMPLER_NAMES)
            raise ConfigError(f"--sampler must be one of {names}, got {self.sampler!r}.")
        if self.compaction not in ("packed", "per_ray"):
            raise ConfigError(
                f"--compaction must be 'packed' or 'per_ray', got {self.compaction!r}."
            )
        if self.random_background and self.sampler not in RANDOM_BACKGROUND_SAMPLERS:
            raise ConfigError(
                f"--random_background needs a sampler that composites on it: "
                f"{', '.join(RANDOM_BACKGROUND_SAMPLERS)}."
            )
        if self.scene_contraction and self.sampler not in CONTRACTING_SAMPLERS:
            raise ConfigError(
                f"--scene_contraction needs --sampler={' or '.join(CONTRACTING_SAMPLERS)} "
                "(the hierarchical sampler's samples, linear in depth, cover a bounded box)."
            )
        if self.proposal_levels > 2:
            raise ConfigError(f"--proposal_levels must be 1 or 2, got {self.proposal_levels}.")
        if self.background_far and self.background_far <= self.far:
            raise ConfigError(
                f"--background_far={self.background_far:g} must exceed --far={self.far:g} "
                "(or be 0: no background beyond --far)."
            )
        if self.contraction_radius <= 0:
            raise ConfigError(
                f"--contraction_radius must be positive, got {self.contraction_radius}."
            )
        if not 0 <= self.grid_decay <= 1:
            raise ConfigError(f"--grid_decay must be in [0, 1], got {self.grid_decay}.")
        if not 0 < self.grid_threshold < 1:
            raise ConfigError(f"--grid_threshold must be in (0, 1), got {self.grid_threshold}.")
        if self.grid_resolution > 1024:
            raise ConfigError(
                f"--grid_resolution={self.grid_resolution} is over 1024 (a 2^30-cell grid); "
                "128 or 256 is plenty."
            )
        _ = self.grid_bounds  # Parses --grid_box, raising ConfigError when malformed.

    def _validate_encoding(self) -> None:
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
        if not (self.hash_lr_mult > 0 and self.hash_adam_eps > 0):
            raise ConfigError("--hash_lr_mult and --hash_adam_eps must be positive.")
        if not (0 <= self.hash_adam_beta1 < 1 and 0 <= self.hash_adam_beta2 < 1):
            raise ConfigError("--hash_adam_beta1 and --hash_adam_beta2 must be in [0, 1).")
        if not self.hash_mlp_l2 >= 0:
            raise ConfigError(f"--hash_mlp_l2 must be >= 0, got {self.hash_mlp_l2}.")

    @property
    def grid_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """The occupancy grid's box as ((x0, y0, z0), (x1, y1, z1)), from --grid_box."""
        text = self.grid_box.strip()
        if not text:
            if self.scene_contraction:  # Everything contracts into the ball of radius 2.
                return (-2.0, -2.0, -2.0), (2.0, 2.0, 2.0)
            if self.use_ndc:
                # Rays of the other cameras cross NDC x, y up to about +-1.45 (fern).
                return (-1.5, -1.5, -1.0), (1.5, 1.5, 1.0)
            # DeepVoxels' near/far rule (camera distance -/+ 1) assumes the unit ball.
            r = 1.5 if self.dataset == "blender" else 1.0
            return (-r, -r, -r), (r, r, r)
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) == 1 and values[0] > 0:
            r = values[0]
            return (-r, -r, -r), (r, r, r)
        if len(values) == 6 and all(a < b for a, b in zip(values[:3], values[3:], strict=True)):
            return tuple(values[:3]), tuple(values[3:])
        raise ConfigError(
            f"--grid_box={self.grid_box!r} must be 'x0,y0,z0,x1,y1,z1' with x0 < x1, y0 < y1 "
            "and z0 < z1, or one positive number r for the cube [-r, r]^3."
        )

    def _validate_processes(self) -> None:
        if self.num_processes < 0 or self.process_id < -1:
            raise ConfigError(
                f"--num_processes must be >= 0 and --process_id >= -1 (got {self.num_processes}, "
                f"{self.process_id}); 0 and -1 mean 'from the cluster environment'."
            )
        address = self.coordinator_address
        if not address and (self.num_processes > 1 or self.process_id > 0):
            raise ConfigError(
                "--num_processes/--process_id need --coordinator_address=host:port (the address "
                "of process 0, the same for every process) or --coordinator_address=auto."
            )
        if not address or address == "auto":
            return
        host, _, port = address.rpartition(":")
        if not host or not port.isdigit():
            raise ConfigError(
                f"--coordinator_address={address!r} must be host:port (e.g. 10.0.0.1:1234) or auto."
            )
        if not 0 <= self.process_id < self.num_processes:
            raise ConfigError(
                f"--coordinator_address={address} needs --num_processes >= 1 and --process_id in "
                f"0..num_processes-1 (got {self.num_processes}, {self.process_id}): one command "
                "per process, each with its own --process_id."
            )

    @property
    def use_ndc(self) -> bool:
        """Whether rays are warped to NDC: forward-facing LLFF scenes only."""
        return self.dataset == "llff" and self.ndc and not self.spherify

    def for_compile(self) -> Config:
        """This config with the run-management fields at their defaults.

        Jitted functions take the config as a static argument; this keeps a change of
        folder or print interval from triggering a recompile.
        """
        defaults = {f.name: f.default for f in dataclasses.fields(self) if f.name in _NOT_COMPILED}
        return dataclasses.replace(self, **defaults)

    def for_rendering(self) -> Config:
        """for_compile() with the fields only the train step reads at their defaults:
        the static config of rendering (and, seed put back, of initialisation)."""
        defaults = {
            f.name: f.default for f in dataclasses.fields(self) if f.name in _TRAIN_STEP_ONLY
        }
        return dataclasses.replace(self.for_compile(), **defaults)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    def save(self, path: str | os.PathLike) -> None:
        """Writes the config as JSON atomically (temp file, then rename)."""
        tmp = f"{path}.tmp"
        with open(tmp, "w") as f:
            f.write(self.to_json() + "\n")
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Config:
        try:
            with open(path) as f:
                values = json.load(f)
        except FileNotFoundError:
            raise ConfigError(f"No config at {path}: is this a jaxnerf train_dir?") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not valid JSON ({e}); restore or delete it.") from None
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{path} has unknown fields {unknown}: written by another version?")
        return cls(**values)


# The built-in scene's preset: the README's first command (its figures: the README's
# results at a glance). experiments/demo.flags holds the same values (a test keeps them
# equal); experiments/demo_hierarchical.flags is the paper's sampler on the same scene.
DEMO_PRESET: dict[str, Any] = {
    "sampler": "occupancy",
    "grid_update_every": 32,
    "grid_update_cells": 65536,
    "grid_update_occupied_cells": 65536,
    "grid_warmup_steps": 128,
    "grid_decay": 0.6,
    "march_steps": 384,
    "samples_per_ray": 7,
    "max_samples_per_ray": 24,
    "train_piece_samples": 1024,
    "random_background": True,
    "batch_size": 1024,
    "net_depth": 4,
    "net_width": 128,
    "skip_layer": 2,
    "net_width_viewdirs": 64,
    "lr_init": 2e-3,
    "lr_final": 1e-4,
    "lr_warmup_steps": 50,
    "max_steps": 2000,
    "print_every": 100,
    "checkpoint_every": 500,
    "near": 2.0,
    "far": 6.0,
    # The built-in scene is rendered through pixel centres, as a real renderer does.
    "pixel_centers": True,
    "eval_at_end": True,
}


def _fields_where(rule: str, value: Any) -> frozenset[str]:
    """The names of the Config fields whose _field rule has this value."""
    return frozenset(f.name for f in dataclasses.fields(Config) if f.metadata[rule] == value)


# The field sets of _field's rules. SAFE_TO_CHANGE_ON_RESUME: what a resumed run may change
# with --allow_config_change (others are refused). NOT_COMPARED_ON_RESUME: what resuming
# does not compare. _NOT_COMPILED: what for_compile() resets. _TRAIN_STEP_ONLY: what
# for_rendering() resets besides.
SAFE_TO_CHANGE_ON_RESUME = _fields_where("resume", "safe")
NOT_COMPARED_ON_RESUME = _fields_where("compared_on_resume", False)
_NOT_COMPILED = _fields_where("compiled", False)
_TRAIN_STEP_ONLY = _fields_where("train_step_only", True)


def config_fields() -> list[dataclasses.Field]:
    return list(dataclasses.fields(Config))


def define_flags() -> None:
    """Defines one absl flag per Config field (call once, in an app's main module)."""
    from absl import flags

    for field in config_fields():
        help_text = field.metadata["help"]
        if field.type in ("bool", bool):
            flags.DEFINE_bool(field.name, field.default, help_text)
        elif field.type in ("int", int):
            flags.DEFINE_integer(field.name, field.default, help_text)
        elif field.type in ("float", float):
            flags.DEFINE_float(field.name, field.default, help_text)
        else:
            flags.DEFINE_string(field.name, field.default, help_text)


# --near/--far for NDC rays when the user gives none.
NDC_BOUNDS = {"near": 0.0, "far": 1.0}

# A function of --data_dir reading the --near/--far of a scene whose bounds are data:
# {"near": ..., "far": ...}, raising ConfigError or DataError when it cannot.
BoundsReader = Callable[[str], dict[str, float]]
# Dataset name -> the BoundsReader of its scenes, None where their bounds are flags.
BoundsReaderOf = Callable[[str], BoundsReader | None]


def with_default_bounds(
    config: Config, given: set[str], bounds_reader_of: BoundsReaderOf
) -> Config:
    """The config with the --near/--far the user left unset at their dataset's defaults.

    NDC rays take 0 and 1; a dataset whose bounds are data takes the scene's, read from
    config.data_dir; any other keeps the flags' defaults.
    given: names of the fields the user set (on the command line, in a flagfile or preset).
    bounds_reader_of: dataset name -> the function reading its scene's bounds, None where
      they are flags (jaxnerf.scenes.datasets.bounds_reader_of; this module reads no files).
    """
    if config.use_ndc:
        # NDC depths run from 0 (the near plane) to 1 (infinity): the Blender defaults
        # of --near/--far mean nothing there.
        bounds = NDC_BOUNDS
    else:
        read_bounds = bounds_reader_of(config.dataset)
        if read_bounds is None or {"near", "far"} <= given:
            return config
        bounds = read_bounds(config.data_dir)
    return dataclasses.replace(
        config, **{name: value for name, value in bounds.items() if name not in given}
    )


def config_from_flags(
    overrides_for_unset: dict[str, Any] | None = None,
    *,
    bounds_reader_of: BoundsReaderOf,
) -> Config:
    """Builds the Config from parsed absl flags.

    overrides_for_unset: values (e.g. a preset) used for flags the user did not set
      on the command line or in a flagfile.
    bounds_reader_of: dataset name -> the function reading its scene's --near/--far, or
      None (jaxnerf.scenes.datasets.bounds_reader_of); see with_default_bounds.
    """
    from absl import flags

    values, given = {}, set()
    for field in config_fields():
        flag = flags.FLAGS[field.name]
        if overrides_for_unset and field.name in overrides_for_unset and not flag.present:
            values[field.name] = overrides_for_unset[field.name]
            given.add(field.name)
        else:
            values[field.name] = flag.value
            if flag.present:
                given.add(field.name)
    return with_default_bounds(Config(**values), given, bounds_reader_of).validate()


def read_flagfile(path: str | os.PathLike) -> dict[str, Any]:
    """Parses a `--name=value` flagfile into typed Config values (for presets)."""
    types = {f.name: f.type for f in config_fields()}
    values: dict[str, Any] = {}
    with open(path) as f:
        for raw_line in f:
            line = raw_line.strip()
            if not line or line.startswith("#"):
                continue
            name, has_value, value = line.removeprefix("--").partition("=")
            if not has_value and name.startswith("no") and types.get(name[2:]) in ("bool", bool):
                name, value = name[2:], "false"
            if name not in types:
                raise ConfigError(f"{path}: unknown flag --{name}.")
            kind = types[name]
            if kind in ("bool", bool):
                values[name] = value.lower() in ("", "true", "1")
            elif kind in ("int", int):
                values[name] = int(value)
            elif kind in ("float", float):
                values[name] = float(value)
            else:
                values[name] = value
    return values
