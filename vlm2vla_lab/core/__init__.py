"""What every stage shares: the paper's constants and the atomic writes.

``actions`` (actions as language and as tokens, App. A.2-A.3), ``prompts`` (every prompt, verbatim),
``paper_examples`` (the paper's worked examples), ``errors`` (the exceptions a user can cause),
``storage`` (write-then-rename, JSON lines, settings checks) and ``progress``. Imports nothing else
from the package.
"""
