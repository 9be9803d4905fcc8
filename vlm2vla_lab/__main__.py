"""``python -m vlm2vla_lab``: the same command line as ``vlm2vla-lab``."""
from .cli import _entry

_entry()
