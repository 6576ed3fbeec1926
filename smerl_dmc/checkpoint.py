"""Training checkpoints: atomic writes, safe loads.

``save(path, state)`` writes a nested structure of dicts / lists / tuples / tensors / numpy arrays /
Python scalars with ``torch.save`` into a temporary file beside ``path``, fsyncs it and renames it
over ``path`` (so a crash never leaves a half-written checkpoint). numpy arrays and numpy scalars
are stored as tagged raw bytes, so environment states (``env.get_state()``) need no conversion.

``load(path)`` reads it back with ``torch.load(weights_only=True)``: nothing but tensors and plain
containers is ever unpickled, so a malicious file cannot run code. A file that is missing, corrupt,
truncated, not a torch file, or a torch file that was not written by ``save`` raises
``CheckpointError`` with one clear message.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "smerl_dmc.checkpoint"
VERSION = 1
_NDARRAY = "__ndarray__"
_NPSCALAR = "__npscalar__"


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read (missing, corrupt, foreign, or mismatched)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        arr = obj if obj.flags.c_contiguous else obj.copy(order="C")  # keeps 0-d arrays 0-d
        if arr.dtype == object:
            raise CheckpointError("cannot checkpoint a numpy array of Python objects")
        raw = torch.frombuffer(bytearray(arr.tobytes()), dtype=torch.uint8) if arr.nbytes \
            else torch.zeros(0, dtype=torch.uint8)
        return {_NDARRAY: raw, "dtype": arr.dtype.str, "shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {_NPSCALAR: _encode(np.asarray(obj)), "dtype": obj.dtype.str}
    if isinstance(obj, dict):
        for key in obj:
            if not isinstance(key, (str, int)):
                raise CheckpointError(f"checkpoint dict keys must be str or int, got {key!r}")
        return {key: _encode(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_encode(v) for v in obj)
    if obj is None or isinstance(obj, (bool, int, float, str, bytes)):
        return obj
    raise CheckpointError(f"cannot checkpoint an object of type {type(obj).__name__}")


def _decode(obj: Any) -> Any:
    if isinstance(obj, dict):
        if _NDARRAY in obj:
            raw = obj[_NDARRAY].numpy().tobytes()
            return np.frombuffer(raw, dtype=np.dtype(obj["dtype"])).reshape(obj["shape"]).copy()
        if _NPSCALAR in obj:
            return _decode(obj[_NPSCALAR])[()]
        return {key: _decode(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_decode(v) for v in obj)
    return obj


def save(path: str | os.PathLike, state: dict) -> None:
    """Atomically write ``state`` to ``path`` (parent directories are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, "state": _encode(state)}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass


def load(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by ``save``; raises ``CheckpointError`` on anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError,
            OSError, AttributeError, TypeError, KeyError, IndexError) as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path} is not a readable smerl_dmc checkpoint (corrupt, truncated, or it holds "
            f"objects other than tensors and plain containers, which are never unpickled): "
            f"{first_line}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a torch file but not a smerl_dmc checkpoint "
                              f"(no '{FORMAT}' format marker)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')!r}; "
                              f"this code reads version {VERSION}")
    return _decode(payload["state"])
