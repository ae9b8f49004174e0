"""The sweep moved into the package: `python -m jaxnerf.sweep` (jaxnerf/sweep/).
`python -m experiments.sweep` forwards to it for one release (experiments/sweep/__main__.py)."""
