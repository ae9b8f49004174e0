"""The optimisation's options: the batch, the learning-rate schedule, Adam (the hash
tables' own too), the steps and the seed, the central crop of the first steps.

A part of the one Config (jaxnerf/config.py composes it): the fields train_step.py
reads, and their checks.
"""

from __future__ import annotations

import dataclasses

from jaxnerf.errors import ConfigError
from jaxnerf.option_rules import option

# The values of --lr_schedule and --matmul_precision.
LR_SCHEDULES = ("log_linear", "exponential_original")
MATMUL_PRECISIONS = ("default", "float32", "tensorfloat32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class OptimisationOptions:
    """The optimisation's fields of Config."""

    batch_size: int = option(
        4096,
        "Rays per training step, drawn from all training images.",
        train_step_only=True,
        minimum=1,
    )
    lr_init: float = option(
        5e-4, "Initial learning rate (log-linear decay to lr_final).", train_step_only=True
    )
    lr_final: float = option(5e-6, "Learning rate at max_steps.", train_step_only=True)
    lr_warmup_steps: int = option(
        0,
        "Steps of warm-up from lr_warmup_mult * lr (0: none).",
        train_step_only=True,
        minimum=0,
    )
    lr_warmup_mult: float = option(
        0.01, "Learning-rate multiplier at the start of warm-up.", train_step_only=True
    )
    lr_schedule: str = option(
        "log_linear",
        "'log_linear': lr_init to lr_final, log-linearly over max_steps (JaxNeRF's). "
        "'exponential_original': lr_init * 0.1^(step / lr_decay_steps), the original NeRF "
        "code's (bmild/nerf; lr_final is then unused). The warm-up applies to either.",
        train_step_only=True,
    )
    lr_decay_steps: int = option(
        250000,
        "exponential_original: steps over which the rate falls tenfold (the code's 1000 * "
        "lrate_decay: 500000 on Blender scenes, 250000 on LLFF, 200000 on DeepVoxels).",
        train_step_only=True,
    )
    adam_eps: float = option(
        1e-8,
        "Adam's epsilon (optax's default; the NeRF paper and code, Keras' Adam: 1e-7).",
        train_step_only=True,
    )
    hash_lr_mult: float = option(
        1.0,
        "Hash encoding: the table's learning rate over the MLP's (the same schedule).",
        train_step_only=True,
    )
    hash_adam_beta1: float = option(
        0.9, "Hash encoding: Adam's beta1 for the table (Instant-NGP's).", train_step_only=True
    )
    hash_adam_beta2: float = option(
        0.99, "Hash encoding: Adam's beta2 for the table (Instant-NGP's).", train_step_only=True
    )
    hash_adam_eps: float = option(
        1e-15,
        "Hash encoding: Adam's epsilon for the table (Instant-NGP's: its entries' gradients "
        "are sparse and small).",
        train_step_only=True,
    )
    # Not train-step-only: the optimizer's state has one more (empty) part when it is on,
    # which init_state must build.
    hash_mlp_l2: float = option(
        0.0,
        "Hash encoding: L2 regularisation of the MLPs' kernels (not their biases, not the "
        "table), added to their gradient before Adam (Instant-NGP's: 1e-6; 0: none).",
    )
    matmul_precision: str = option(
        "default",
        "Precision of float32 matmuls on GPUs and TPUs, set at the start of training "
        "(jax_default_matmul_precision): 'default' (jax's: TF32 on Ampere and newer NVIDIA "
        "GPUs, bfloat16 on TPUs), 'float32' (the original code's, on a V100), "
        "'tensorfloat32' or 'bfloat16'. No effect on CPUs, which multiply float32 in float32.",
    )
    max_steps: int = option(
        300000, "Training steps.", resume="safe", train_step_only=True, minimum=1
    )
    seed: int = option(
        0,
        "Seed for initialisation and every random draw of training.",
        train_step_only=True,
        minimum=0,
    )
    # Not compiled: the central-crop rays reach the train step as an index array.
    precrop_steps: int = option(
        0,
        "First steps drawing rays only from the image centres (the paper's code: 0; "
        "nerf-pytorch's Blender configs: 500).",
        compiled=False,
        minimum=0,
    )
    precrop_fraction: float = option(
        0.5,
        "Side of the central crop of --precrop_steps, as a fraction of the image side.",
        compiled=False,
    )

    def check_optimisation(self) -> None:
        """Raises ConfigError naming the flag when a rate or schedule cannot work."""
        if not (self.lr_init > 0 and self.lr_final > 0):
            raise ConfigError("--lr_init and --lr_final must be positive.")
        if not 0 < self.precrop_fraction <= 1:
            raise ConfigError(f"--precrop_fraction must be in (0, 1], got {self.precrop_fraction}.")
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
        if not (self.hash_lr_mult > 0 and self.hash_adam_eps > 0):
            raise ConfigError("--hash_lr_mult and --hash_adam_eps must be positive.")
        if not (0 <= self.hash_adam_beta1 < 1 and 0 <= self.hash_adam_beta2 < 1):
            raise ConfigError("--hash_adam_beta1 and --hash_adam_beta2 must be in [0, 1).")
        if not self.hash_mlp_l2 >= 0:
            raise ConfigError(f"--hash_mlp_l2 must be >= 0, got {self.hash_mlp_l2}.")
