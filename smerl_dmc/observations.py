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


def layout(observation_spec, policy_keys: Sequence[str] | None,
           discriminator_keys: Sequence[str] | None = None):
    """How observations are flattened for the networks: ``(keys, sizes, size, policy_dim,
    discriminator_columns, is_dict)`` -- the key order of the flat vector (the policy's keys,
    then the discriminator's others), each key's flat size, the total size, the policy input's
    size (its prefix), the discriminator input's column indices, and whether observations are
    dicts. ``None`` keys: every key of the spec in its order (a discriminator: the policy's)."""
    if isinstance(observation_spec, Mapping):
        spec_map = dict(observation_spec)
    else:
        spec_map = {"observation": observation_spec}
    available = list(spec_map)
    policy_keys = tuple(available) if policy_keys is None else tuple(policy_keys)
    discriminator_keys = policy_keys if discriminator_keys is None else tuple(discriminator_keys)
    for key in (*policy_keys, *discriminator_keys):
        if key not in spec_map:
            raise ValueError(f"unknown observation key {key!r}; the environment's observation "
                             f"keys are: {', '.join(available)}")
    keys = list(policy_keys) + [k for k in discriminator_keys if k not in policy_keys]
    sizes = {k: int(np.prod(spec_map[k].shape, dtype=np.int64)) for k in keys}
    offsets, start = {}, 0
    for k in keys:
        offsets[k] = start
        start += sizes[k]
    policy_dim = sum(sizes[k] for k in policy_keys)
    disc_cols = np.concatenate([np.arange(offsets[k], offsets[k] + sizes[k])
                                for k in discriminator_keys]).astype(np.int64)
    return keys, sizes, start, policy_dim, disc_cols, isinstance(observation_spec, Mapping)
