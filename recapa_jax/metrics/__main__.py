"""``python -m recapa_jax.metrics``: see :mod:`recapa_jax.metrics.cli`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
