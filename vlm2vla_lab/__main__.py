"""``python -m vlm2vla_lab``: the same command line as ``vlm2vla-lab``."""

from .cli import entry_point

entry_point()
