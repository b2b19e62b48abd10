"""``python -m recapa_jax.metrics``: see :mod:`recapa_jax.metrics.io.cli`."""

import sys

from .io.cli import main

if __name__ == "__main__":
    sys.exit(main())
