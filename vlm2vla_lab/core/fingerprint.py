"""The project's one fingerprint: what a thing is, as a short hash that caches and resumed jobs compare.

``fingerprint(what, blobs)`` hashes ``repr(what)`` (a plain description: names, settings) and then
each ``(name, bytes)`` blob (weights, files, frames) with SHA-256, and keeps 16 hex digits. The
policies (``Policy.fingerprint``, ``closed_loop.policy_fingerprint``) and the relabeled trajectories
(``relabel.trajectory_fingerprint``) are all hashed this way.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

DIGITS = 16


def fingerprint(what, blobs: Iterable[tuple[str, bytes]] = ()) -> str:
    """SHA-256 of ``repr(what)``, then of each blob's name and bytes, in order: 16 hex digits."""
    h = hashlib.sha256(repr(what).encode())
    for name, data in blobs:
        h.update(name.encode())
        h.update(data)
    return h.hexdigest()[:DIGITS]
