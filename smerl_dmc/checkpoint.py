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
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from smerl_dmc import files

FORMAT = "smerl_dmc.checkpoint"
VERSION = 1
_NDARRAY = "__ndarray__"
_NPSCALAR = "__npscalar__"


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read (missing, corrupt, foreign, or mismatched)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu()
        # torch.save writes a tensor's whole storage: a view into a larger one (a population
        # member's parameters are views of the stacked tensors) is saved on its own
        if t.untyped_storage().nbytes() != t.numel() * t.element_size():
            t = t.clone()
        return t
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
        return {_encode(key): _encode(value) for key, value in obj.items()}
    if isinstance(obj, list):
        return [_encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_encode(v) for v in obj)
    if isinstance(obj, str):
        return _own_copy(obj)
    if obj is None or isinstance(obj, (bool, int, float, bytes)):
        return obj
    raise CheckpointError(f"cannot checkpoint an object of type {type(obj).__name__}")


def _own_copy(text: str) -> str:
    """``text`` as a string object of its own. pickle writes a string it has seen before (the
    same object) as a reference to it, so a file's bytes would depend on which of its strings
    one process happens to share (a config value and a dict key both the interned literal
    ``"discriminator"`` in a training process, two objects in one that read the config from
    JSON); with every string its own object, the bytes depend on the values only. (CPython
    keeps one object per string of length 0 or 1, the same in every process.)"""
    return text.encode("utf-8", "surrogatepass").decode("utf-8", "surrogatepass")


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


class _Writer:
    """The file torch.save streams into, remembering the OSError of a failed write."""

    def __init__(self, f):
        self._f = f
        self.error: OSError | None = None

    def write(self, data) -> int:
        try:
            return self._f.write(data)
        except OSError as err:
            self.error = err
            raise

    def flush(self) -> None:
        self._f.flush()


def save(path: str | os.PathLike, state: dict) -> None:
    """Atomically and durably write ``state`` to ``path`` (parent directories are created)."""
    payload = {"format": FORMAT, "version": VERSION, "state": _encode(state)}
    with files.atomic_open(path, "wb", durable=True) as f:
        writer = _Writer(f)
        try:
            torch.save(payload, writer)
        except RuntimeError:
            if writer.error is not None:  # torch hides a failed write (a full disk) in an
                raise writer.error from None  # obscure RuntimeError: raise the OSError
            raise


def _load_failure(err: BaseException) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, in one line. torch's own message
    for a refused object advises loading with ``weights_only=False``: exactly wrong for a file
    of unknown origin, so only the refused object is named."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()
    if "weights_only" in text or "Weights only load failed" in text:
        reason = next((line.strip() for line in text.splitlines()
                       if line.strip().startswith(("WeightsUnpickler error",
                                                   "Trying to load unsupported"))), "")
        reason = reason.removeprefix("WeightsUnpickler error:").strip()
        return ("it holds objects other than tensors and plain containers, which are never "
                "unpickled, so it was not written by smerl_dmc" + (f" ({reason})" if reason
                                                                   else ""))
    first_line = text.splitlines()[0] if text else type(err).__name__
    return f"corrupt or truncated ({first_line})"


def load(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by ``save``; raises ``CheckpointError`` on anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError,
            OSError, AttributeError, TypeError, KeyError, IndexError) as err:
        raise CheckpointError(f"{path} is not a readable smerl_dmc checkpoint: "
                              f"{_load_failure(err)}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is a torch file but not a smerl_dmc checkpoint "
                              f"(no '{FORMAT}' format marker)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')!r}; "
                              f"this code reads version {VERSION}")
    return _decode(payload["state"])
