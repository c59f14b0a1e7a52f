"""``python -m lasersteer``: the same as the ``lasersteer`` command."""

from .cli import run

run()
