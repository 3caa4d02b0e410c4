"""Random streams named by what they draw for, so that results do not depend on the order of work
or the number of processes."""

from __future__ import annotations

import zlib

import numpy as np


def stream(seed: int, name: str, *ids: int) -> np.random.Generator:
    """The generator of (seed, name, ids...): e.g. (collection seed, clip, set, snippet, episode)."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), *ids])
