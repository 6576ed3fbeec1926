"""Flattening dm_env observations (an OrderedDict of arrays, or one array) for the networks."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def flatten(observation, keys: Sequence[str], key_sizes: Mapping[str, int], size: int,
            is_dict: bool) -> np.ndarray:
    """``observation[k]`` for ``k`` in ``keys`` concatenated into a new float32 ``[size]``."""
    if not is_dict:
        return np.asarray(observation, dtype=np.float32).reshape(-1).copy()
    out = np.empty(size, dtype=np.float32)
    start = 0
    for key in keys:
        n = key_sizes[key]
        out[start:start + n] = np.asarray(observation[key]).reshape(-1)
        start += n
    return out
