"""`python -m jsmoke ...`, the same as the `jsmoke` command."""

from .cli import run

run()
