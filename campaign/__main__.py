"""``python -m campaign``: the campaign CLI."""

import sys

from campaign.cli import main

sys.exit(main())
