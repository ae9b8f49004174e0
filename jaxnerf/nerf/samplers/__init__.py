"""The samplers behind one interface (base.Sampler): hierarchical, occupancy, proposal,
each with its options module (*_options.py, the fields of Config it reads, and its
kind); registry.py maps --sampler's value to its implementation.

Nothing is imported here: the options modules are read when the config is built,
before any sampler's code (and jax) is.
"""
