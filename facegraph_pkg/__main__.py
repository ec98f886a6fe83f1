"""``python -m facegraph ...`` is the ``facegraph`` command (for machines where the console script
is not on PATH)."""

import sys

from facegraph.runtime.cli import main

sys.exit(main())
