"""`python -m rtctl`: the same as the `rtctl` command."""

import sys

from rtctl.apps.cli import main

sys.exit(main())
