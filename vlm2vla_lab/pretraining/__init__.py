"""The micro base's own stage: how it is pretrained and how its design is chosen.

``pretrain`` (the curriculum: stage 1's vision on dense and position targets, then language on the
mini-internet with the tower frozen), ``minibench`` (the held-out VQA benchmark and its scorer),
``ladder`` (what each pretraining rung can learn), ``vision_probe`` (what the frozen image tokens
hold) and ``tower_search`` (towers ranked by it, and the stage-1 gate). Imports ``core``, ``sim``
and ``models``.
"""
