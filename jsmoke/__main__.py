"""`python -m jsmoke ...`, the same as the `jsmoke` command."""

import sys

from .cli import main

sys.exit(main())
