"""`python -m jaxcal.cli`: the `jaxcal` command."""

import sys

from .main import main

sys.exit(main())
