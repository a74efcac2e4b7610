"""``python -m dualmpc`` runs the command-line tool."""

import sys

from dualmpc.cli import main

if __name__ == "__main__":
    sys.exit(main())
