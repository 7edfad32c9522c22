"""`python -m kitejax.cli ...` runs the `kitejax` command line."""

import sys

from ._main import main

sys.exit(main())
