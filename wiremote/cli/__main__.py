# PYTHON_ARGCOMPLETE_OK
"""`python -m wiremote.cli`: the same as the `wiremote` console script."""

import sys

from wiremote.cli.main import main

sys.exit(main())
