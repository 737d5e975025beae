"""Atomic checkpoints: round trip, corruption/truncation detection, RNG capture/restore."""
import os
import random

import numpy as np
import pytest
import torch

from dbmm_rl.common.checkpoint import CheckpointError, capture_rng_state, load_checkpoint, restore_rng_state, save_checkpoint


def _state():
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    return {"model": model.state_dict(), "optimizer": opt.state_dict(), "loop": 3,
            "rows": [{"loop": 0, "elbo": -0.5}], "buffer": {"observation": torch.arange(12).reshape(3, 4)}}


def test_round_trip(tmp_path):
    state = _state()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, state)
    loaded = load_checkpoint(path)
    assert loaded["loop"] == 3 and loaded["rows"] == state["rows"]
    for k, v in state["model"].items():
        assert torch.equal(loaded["model"][k], v)
    assert torch.equal(loaded["buffer"]["observation"], state["buffer"]["observation"])
    assert loaded["optimizer"]["state"][0]["exp_avg"].shape == (2, 3)
    # no temporary files left behind
    assert os.listdir(tmp_path) == ["ckpt.pt"]


def test_overwrite_is_atomic_replace(tmp_path):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"loop": 0})
    inode_before = path.stat().st_ino
    save_checkpoint(path, {"loop": 1})
    assert load_checkpoint(path)["loop"] == 1
    # a new file was renamed over the old one rather than the old one rewritten in place
    assert path.stat().st_ino != inode_before


@pytest.mark.parametrize("damage", ["truncate", "flip", "empty", "garbage"])
def test_damaged_checkpoint_raises_clear_error(tmp_path, damage):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, _state())
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":
        data[-10] ^= 0xFF
    elif damage == "empty":
        data = bytearray()
    else:
        data = bytearray(b"not a checkpoint at all" * 10)
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="ckpt.pt"):
        load_checkpoint(path)


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")


def test_rng_capture_restore(tmp_path):
    g = torch.Generator().manual_seed(5)
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    state = capture_rng_state({"env": g})
    save_checkpoint(tmp_path / "rng.pt", {"rng": state})
    expected = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)], torch.rand(3, generator=g))
    # scramble everything, then restore from disk
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    g.manual_seed(99)
    restore_rng_state(load_checkpoint(tmp_path / "rng.pt")["rng"], {"env": g})
    got = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)], torch.rand(3, generator=g))
    assert torch.equal(got[0], expected[0])
    assert np.array_equal(got[1], expected[1])
    assert got[2] == expected[2]
    assert torch.equal(got[3], expected[3])
    with pytest.raises(CheckpointError, match="policy"):
        restore_rng_state(state, {"policy": torch.Generator()})
