"""`python -m sbhl_jax.cli`: the `sbhl` command line."""

import sys

from . import main

sys.exit(main())
