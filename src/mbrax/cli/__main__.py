"""`python -m mbrax.cli`."""

from mbrax.cli import entrypoint

entrypoint()
