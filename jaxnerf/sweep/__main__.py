"""`python -m jaxnerf.sweep`: defines the sweep's flags and runs its main()."""

from absl import app

from jaxnerf import sweep
from jaxnerf.errors import run_main
from jaxnerf.sweep import cli

# absl's --help prints the main module's docstring: make it the package's usage text.
__doc__ = sweep.__doc__

if __name__ == "__main__":
    cli.define_flags()
    app.run(lambda argv: run_main(cli.main, argv))
