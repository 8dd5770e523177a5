"""``python -m heli_2dof.cli``: the ``heli`` command."""

import sys

from heli_2dof.cli.main import main

sys.exit(main())
