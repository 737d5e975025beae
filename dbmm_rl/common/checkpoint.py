"""Atomic, integrity-checked checkpoints of a training run.

A checkpoint is one file: a magic header, the SHA-256 of the payload, the payload length and
the payload (``torch.save`` of a dict of tensors, numbers, strings, lists and dicts — nothing
that needs ``pickle`` beyond what ``torch.load(weights_only=True)`` accepts). It is written to
a temporary file in the same directory, flushed and fsynced, then moved over the old one with
``os.replace``: a reader sees either the previous checkpoint or the new one, never half of one.
A truncated or corrupt file raises :class:`CheckpointError` naming the path and the defect,
before anything reaches ``torch.load``.

The file gets the mode of the run's other outputs (0666 less the umask, usually 0644), not
the 0600 of a temporary file.

RNG helpers capture and restore torch's, numpy's and Python's global generators and any named
``torch.Generator`` (env, policy, reference filters).

:func:`fault_point` marks places where tests interrupt a run deterministically
(environment variable ``DBMM_RL_FAULT``).
"""
from __future__ import annotations

import hashlib
import io
import os
import random
import signal
import struct
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from dbmm_rl.common.errors import UserError

__all__ = ["CheckpointError", "save_checkpoint", "load_checkpoint", "capture_rng_state", "restore_rng_state",
           "fault_point", "FAULT_ENV", "atomic_write_bytes", "atomic_write_text", "atomic_torch_save"]

_MAGIC = b"DBMMCKPT\x01"
_HEADER = struct.Struct(f"<{len(_MAGIC)}s32sQ")  # magic, sha256, payload length


FAULT_ENV = "DBMM_RL_FAULT"
_fault_hits: Counter = Counter()


class CheckpointError(UserError):
    """A checkpoint file is missing, truncated, corrupt or of an unknown format.

    Examples:
        >>> try:
        ...     load_checkpoint("/nonexistent/checkpoint.pt")
        ... except CheckpointError as err:
        ...     print(err)
        checkpoint '/nonexistent/checkpoint.pt' does not exist
    """


def fault_point(label: str) -> None:
    """Send this process a signal the n-th time ``label`` is reached, if asked to.

    ``DBMM_RL_FAULT="<label>:<n>:<SIGNAL>"`` (``SIGNAL`` one of ``KILL``, ``INT``, ``TERM``)
    lets a test interrupt a run at an exact point, e.g. ``checkpoint_write:2:KILL`` kills the
    process inside its second checkpoint write. Unset (the normal case), this does nothing.

    Examples:
        >>> fault_point("checkpoint_write")  # DBMM_RL_FAULT unset: no effect
    """
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    parts = spec.split(":")
    if len(parts) != 3 or not parts[1].isdigit() or parts[2] not in ("KILL", "INT", "TERM"):
        raise ValueError(f"{FAULT_ENV}={spec!r}: expected '<label>:<n>:<KILL|INT|TERM>'")
    _fault_hits[label] += 1
    if parts[0] == label and int(parts[1]) == _fault_hits[label]:
        os.kill(os.getpid(), getattr(signal, "SIG" + parts[2]))


def _file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> None:
    """Write ``state`` to ``path`` atomically (temporary file + fsync + ``os.replace``).

    Examples:
        >>> import tempfile, torch
        >>> path = Path(tempfile.mkdtemp()) / "checkpoint.pt"
        >>> save_checkpoint(path, {"loop": 3, "weights": torch.zeros(2)})
        >>> load_checkpoint(path)["loop"]
        3
    """
    buffer = io.BytesIO()
    torch.save(dict(state), buffer)
    payload = buffer.getvalue()
    header = _HEADER.pack(_MAGIC, hashlib.sha256(payload).digest(), len(payload))
    atomic_write_bytes(path, header + payload, fault="checkpoint_write")


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fault: str | None = None) -> None:
    """Write ``data`` to ``path`` atomically: temporary file in the same directory, fsync,
    the mode of any other output (umask), ``os.replace``, fsync of the directory.

    ``fault`` names the :func:`fault_point` hit just before the rename (kill-and-resume tests).

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "out.txt"
    >>> atomic_write_bytes(path, b"done")
    >>> path.read_bytes()
    b'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, _file_mode())
        if fault is not None:
            fault_point(fault)
        os.replace(tmp_name, path)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    # The rename is durable only once the directory entry is on disk.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_torch_save(path: str | os.PathLike, obj) -> None:
    """``torch.save(obj)`` to ``path`` through :func:`atomic_write_bytes` (a reader sees the old
    file or the new one, never half of one).

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "x.pt"
    >>> atomic_torch_save(path, {"a": torch.ones(2)})
    >>> torch.load(path)["a"].tolist()
    [1.0, 1.0]
    """
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (example there).

    Raises:
        CheckpointError: the file is missing, shorter than its header says (truncated), its
            checksum does not match (corrupt), or it is not a dbmm-rl checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    data = path.read_bytes()
    if len(data) < _HEADER.size:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated: {len(data)} bytes, header needs {_HEADER.size}")
    magic, digest, length = _HEADER.unpack_from(data)
    if magic != _MAGIC:
        raise CheckpointError(f"checkpoint {str(path)!r} is not a dbmm-rl checkpoint (bad magic {magic!r})")
    payload = data[_HEADER.size:]
    if len(payload) != length:
        raise CheckpointError(
            f"checkpoint {str(path)!r} is truncated or padded: payload has {len(payload)} bytes, header says {length}")
    if hashlib.sha256(payload).digest() != digest:
        raise CheckpointError(f"checkpoint {str(path)!r} is corrupt: SHA-256 of the payload does not match its header")
    try:
        state = torch.load(io.BytesIO(payload), weights_only=True)
    except Exception as err:  # the checksum matched, so this is a format/version problem
        raise CheckpointError(f"checkpoint {str(path)!r} could not be decoded: {err}") from err
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint {str(path)!r} holds a {type(state).__name__}, expected a dict")
    return state


def capture_rng_state(generators: Mapping[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Global torch / numpy / Python RNG states plus the states of named torch generators.

    Examples:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> state = capture_rng_state({"env": g})
        >>> first = torch.rand(2, generator=g)
        >>> restore_rng_state(state, {"env": g})
        >>> torch.equal(torch.rand(2, generator=g), first)
        True
    """
    np_name, np_keys, np_pos, np_gauss, np_cached = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"name": np_name, "keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                  "has_gauss": int(np_gauss), "cached_gaussian": float(np_cached)},
        "python": {"version": py_version, "state": list(py_state), "gauss": py_gauss},
        "generators": {name: g.get_state() for name, g in (generators or {}).items()},
    }


def restore_rng_state(state: Mapping[str, Any], generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Inverse of :func:`capture_rng_state` (example there); every named generator must be
    present in ``state``."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state((np_state["name"], np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["cached_gaussian"]))
    py_state = state["python"]
    random.setstate((py_state["version"], tuple(py_state["state"]), py_state["gauss"]))
    saved = state["generators"]
    for name, generator in (generators or {}).items():
        if name not in saved:
            raise CheckpointError(f"checkpoint has no RNG state for generator {name!r}; it has {sorted(saved)}")
        generator.set_state(saved[name])
