"""``python -m dualmpc`` runs the command-line tool."""

import sys

from dualmpc.cli import main

sys.exit(main())
