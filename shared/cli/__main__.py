"""`python -m shared.cli`: the `coop` command."""

import sys

from shared.cli import main

sys.exit(main())
