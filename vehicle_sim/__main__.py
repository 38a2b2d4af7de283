"""``python -m vehicle_sim``: the same as the ``vehicle-sim`` console script."""

import sys

from vehicle_sim.cli import main

sys.exit(main())
