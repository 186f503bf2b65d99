"""``python -m mamba_policy.sweep CELL_DIR``: run one cell (what the local executor starts per cell)."""

import sys

from .cli import _cell_main

sys.exit(_cell_main(sys.argv[1:]))
