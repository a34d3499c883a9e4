"""``python -m difflight``: the ``difflight`` command (see difflight/_cli.py)."""

import sys

from ._cli import main

sys.exit(main())
