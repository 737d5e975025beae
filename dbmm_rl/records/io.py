"""Save and load a trained DBMM without its simulator.

A ``model.pt`` file is ``torch.save`` of a plain dict, loadable with
``torch.load(weights_only=True)``::

    {"format": "dbmm-rl/model", "version": 1,
     "build_kwargs": {...},      # the keyword arguments of dbmm_rl.build_dbmm
     "state_dict": {...},        # DBMM.state_dict()
     "meta": {...}}              # free-form JSON-like information (data file, K, ELBO, ...)

:func:`load_model` accepts such a file, a ``dbmm-fit`` run directory (it holds ``model.pt``), a
``dbmm-train`` run directory or its ``checkpoint.pt`` (the integrity-checked checkpoint of
:mod:`dbmm_rl.common.checkpoint`, whose ``config`` entry describes the architecture). No environment is
built: the state and action spaces of a benchmark run come from the benchmark's model
description.
"""
from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from dbmm_rl.common.checkpoint import atomic_write_bytes
from dbmm_rl.common.errors import UserError
from dbmm_rl.model.dbmm import build_dbmm

__all__ = ["MODEL_FORMAT", "MODEL_VERSION", "save_model", "load_model", "model_build_kwargs"]

MODEL_FORMAT = "dbmm-rl/model"
MODEL_VERSION = 1
MODEL_FILE = "model.pt"
CHECKPOINT_FILE = "checkpoint.pt"


def model_build_kwargs(dbmm) -> dict[str, Any]:
    """The ``build_dbmm`` keyword arguments that rebuild ``dbmm``'s architecture.

    Raises:
        ValueError: ``dbmm`` was not made by ``build_dbmm`` (it has no ``build_kwargs``).
    """
    kwargs = getattr(dbmm, "build_kwargs", None)
    if not isinstance(kwargs, Mapping):
        raise UserError("dbmm: has no build_kwargs (build it with dbmm_rl.build_dbmm, or set "
                        "dbmm.build_kwargs to the dict of build_dbmm arguments)")
    return dict(kwargs)


def _atomic_torch_save(obj: Any, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def save_model(dbmm, path: str | os.PathLike, meta: Mapping[str, Any] | None = None) -> Path:
    """Write ``dbmm`` to ``path`` (a file, or a directory that receives ``model.pt``), atomically.

    Args:
        dbmm: a :class:`~dbmm_rl.model.dbmm.DBMM` built by ``build_dbmm`` (it carries ``build_kwargs``).
        path: target file, or an existing directory.
        meta: JSON-like information stored beside the weights.

    Returns:
        the path written.

    >>> import tempfile, torch
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> m = build_dbmm(belief="categorical", n_states=3, n_actions=2, observation="categorical",
    ...                n_observations=4, architecture="bayes_kappa", hidden=8)
    >>> d = tempfile.mkdtemp()
    >>> m2 = load_model(save_model(m, d, meta={"note": "example"}))
    >>> all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), m2.state_dict().values()))
    True
    """
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILE
    state = {k: v.detach().cpu().clone() for k, v in dbmm.state_dict().items()}
    _atomic_torch_save({"format": MODEL_FORMAT, "version": MODEL_VERSION, "build_kwargs": model_build_kwargs(dbmm),
                        "state_dict": state, "meta": dict(meta or {})}, path)
    return path



def _benchmark_spaces(env_name: str) -> dict[str, Any]:
    """State/action/observation sizes of a benchmark, from its model description (no env)."""
    if env_name == "bridge":
        from envs.bridge import BridgeModel

        model = BridgeModel()
        return {"discrete": True, "n_states": model.n_states, "n_actions": model.n_actions,
                "n_observations": model.n_observations, "obs_dim": None}
    if env_name == "railway":
        from envs.railway import RailwayModel

        model = RailwayModel()
        return {"discrete": True, "n_states": model.n_states, "n_actions": model.n_actions,
                "n_observations": getattr(model, "n_observations", None), "obs_dim": 1}
    if env_name == "continuous":
        return {"discrete": False, "n_states": 1, "action_dim": 1, "obs_dim": 1}
    raise UserError(f"checkpoint config: env.name = {env_name!r} is not a known benchmark "
                    "(bridge, continuous, railway)")


def _train_build_kwargs(config: Mapping[str, Any]) -> dict[str, Any]:
    """``build_dbmm`` kwargs of a ``dbmm-train`` run from its saved config (mirrors the trainer)."""
    try:
        env_name = config["env"]["name"]
        kwargs = dict(config["env"]["dbmm"])
        model = dict(config["model"])
    except (KeyError, TypeError) as err:
        raise UserError(f"checkpoint config: missing entry {err} (expected env.name, env.dbmm, model)") from None
    model.pop("name", None)
    n_latent = model.pop("n_latent", None)
    kwargs.update(model)
    spaces = _benchmark_spaces(env_name)
    if spaces["discrete"]:
        kwargs["n_states"] = spaces["n_states"] if n_latent is None else n_latent
        kwargs["n_actions"] = spaces["n_actions"]
    else:
        kwargs["n_states"] = 1 if n_latent is None else n_latent
        kwargs["action_dim"] = spaces["action_dim"]
    if kwargs.get("observation") == "categorical":
        kwargs["n_observations"] = spaces["n_observations"]
    else:
        kwargs["obs_dim"] = spaces["obs_dim"]
    return kwargs


def _load_model_file(path: Path):
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:
        raise UserError(f"{str(path)!r}: not a readable model file ({err})") from err
    if not isinstance(payload, dict) or payload.get("format") != MODEL_FORMAT:
        raise UserError(f"{str(path)!r}: format {payload.get('format') if isinstance(payload, dict) else None!r}, "
                        f"expected {MODEL_FORMAT!r}")
    if payload.get("version") != MODEL_VERSION:
        raise UserError(f"{str(path)!r}: version {payload.get('version')!r}, expected {MODEL_VERSION}")
    for key in ("build_kwargs", "state_dict"):
        if key not in payload:
            raise UserError(f"{str(path)!r}: entry {key!r} is missing")
    dbmm = build_dbmm(**payload["build_kwargs"])
    dbmm.load_state_dict(payload["state_dict"])
    dbmm.meta = dict(payload.get("meta") or {})
    return dbmm


def _load_checkpoint_file(path: Path):
    from dbmm_rl.common.checkpoint import load_checkpoint

    state = load_checkpoint(path)
    for key in ("config", "model"):
        if key not in state:
            raise UserError(f"{str(path)!r}: checkpoint has no {key!r} entry")
    dbmm = build_dbmm(**_train_build_kwargs(state["config"]))
    from dbmm_rl.training.averaging import averaged_state_dict

    # optim.ema_decay: the averaged weights are the ones the run collected and was evaluated with
    dbmm.load_state_dict(averaged_state_dict(state["model"], state.get("average")))
    dbmm.meta = {"source": "dbmm-train", "loop": state.get("loop"), "env": state["config"]["env"]["name"]}
    return dbmm


def load_model(path: str | os.PathLike):
    """The trained :class:`~dbmm_rl.model.dbmm.DBMM` at ``path``, in eval mode, on the CPU.

    Args:
        path: a ``dbmm-fit`` run directory or its ``model.pt``; a ``dbmm-train`` run directory
            or its ``checkpoint.pt``.

    The returned model has ``build_kwargs`` and ``meta`` (what was saved beside the weights).

    >>> import tempfile
    >>> from dbmm_rl.model.dbmm import build_dbmm
    >>> run_dir = tempfile.mkdtemp()  # as a dbmm-fit run directory holds model.pt
    >>> _ = save_model(build_dbmm(belief="categorical", n_states=2, n_actions=2, observation="categorical",
    ...                           n_observations=3), f"{run_dir}/model.pt", meta={"source": "example"})
    >>> model = load_model(run_dir)
    >>> model.meta["source"], model.training, model.spaces()["n_observations"]
    ('example', False, 3)

    Raises:
        ValueError: the path does not exist, holds neither file, or the file is not a model
            (``CheckpointError``, a ``ValueError``, for a truncated or corrupt checkpoint).
    """
    path = Path(path)
    if path.is_dir():
        if (path / MODEL_FILE).is_file():
            path = path / MODEL_FILE
        elif (path / CHECKPOINT_FILE).is_file():
            path = path / CHECKPOINT_FILE
        else:
            raise UserError(f"{str(path)!r}: the directory holds neither {MODEL_FILE} (dbmm-fit) nor "
                            f"{CHECKPOINT_FILE} (dbmm-train)")
    elif not path.is_file():
        raise UserError(f"{str(path)!r}: no such file or directory")
    with open(path, "rb") as handle:
        head = handle.read(8)
    dbmm = _load_checkpoint_file(path) if head == b"DBMMCKPT" else _load_model_file(path)
    return dbmm.eval()
