"""`python -m scantalk` runs the command line."""

import sys

from scantalk.cli import main

sys.exit(main())
