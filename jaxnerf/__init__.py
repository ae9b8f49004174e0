"""jaxnerf: Neural Radiance Fields (Mildenhall et al. 2020) in JAX and Flax."""

__version__ = "0.1.0"
