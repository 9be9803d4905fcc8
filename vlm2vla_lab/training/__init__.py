"""Fine-tuning a base VLM into a VLA (Sec. 3.2): LoRA or full SFT on D_lan rows with TRL, run
folders, and the recipes of every shipped policy. Imports ``core``, ``data``, ``sim`` and ``models``.
"""
