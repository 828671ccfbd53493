"""Checkpoints are read without executing code (issue 16, security)."""

import pytest
import torch

from ngvu_torch.checkpoint import load_checkpoint, save_checkpoint
from ngvu_torch.errors import ConfigError

RAN = []


def _mark(message):
    RAN.append(message)


class Payload:
    """A pickled object whose unpickling would run code."""

    def __reduce__(self):
        return (_mark, ("code ran",))


def test_round_trip_of_tensors_and_json_meta(tmp_path):
    w = torch.linspace(0, 1, 7, dtype=torch.float64)
    p = save_checkpoint(tmp_path / "c.pt", {"w": w, "b": torch.tensor([3], dtype=torch.int64)},
                        {"epoch": 3, "names": ["a", "b"], "lr": 1e-3})
    tensors, meta = load_checkpoint(p)
    assert torch.equal(tensors["w"], w) and tensors["b"].tolist() == [3]
    assert meta == {"epoch": 3, "names": ["a", "b"], "lr": 1e-3}


@pytest.mark.parametrize("obj", [Payload(), {"tensors": {"w": torch.ones(2)}, "meta": Payload()}])
def test_a_checkpoint_carrying_a_pickled_object_is_refused_without_running_it(tmp_path, obj):
    p = tmp_path / "evil.pt"
    torch.save(obj, p)  # the default pickler writes any object
    with pytest.raises(ConfigError, match="refused, it is no plain tensor checkpoint"):
        load_checkpoint(p)
    assert RAN == []
    torch.load(p, weights_only=False)  # the unrestricted loader does run it: the payload is real
    assert RAN == ["code ran"]
    RAN.clear()


def test_bad_meta_and_layout_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="meta must be plain JSON"):
        save_checkpoint(tmp_path / "c.pt", {}, {"f": object()})
    with pytest.raises(ConfigError, match="name -> torch.Tensor"):
        save_checkpoint(tmp_path / "c.pt", {"w": [1.0]}, {})
    torch.save({"w": torch.ones(1)}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="not written by save_checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="file not found"):
        load_checkpoint(tmp_path / "none.pt")
