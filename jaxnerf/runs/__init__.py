"""A training run's life on a machine: its folder (checkpoints, saved config and newest
state, evaluation, validation view, TensorBoard logs), the training loop, its guards and
its stop signal. The step itself is jaxnerf/training/."""
