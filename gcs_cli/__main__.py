"""``python -m gcs_cli``: the same as the ``gcs`` console script."""

import sys

from gcs_cli.cli import main

sys.exit(main())
