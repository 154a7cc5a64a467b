"""meshloc.util.torch_helpers: checkpoint unwrapping, strict loading with and without derived buffers."""

from __future__ import annotations

import pytest
import torch

from meshloc.util.torch_helpers import load_strict, read_checkpoint, read_state_dict, resolve_device


class Err(Exception):
    pass


class Net(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = torch.nn.Linear(3, 2)
        self.bn = torch.nn.BatchNorm1d(2)
        self.register_buffer("derived", torch.arange(4.0))  # a buffer checkpoints may lack


def _ref_state() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    ref = Net()
    ref.bn.running_mean.fill_(0.5)
    return ref.state_dict()


def test_read_state_dict_unwraps_and_strips(tmp_path):
    ref = _ref_state()
    p = tmp_path / "wrapped.pth"
    torch.save({"epoch": 3, "state_dict": {f"module.{k}": v for k, v in ref.items()}}, p)
    state = read_state_dict(p, Err, "net")
    assert set(state) == set(ref) and all(torch.equal(state[k], ref[k]) for k in ref)
    raw = read_checkpoint(p, Err)  # as stored
    assert raw["epoch"] == 3 and "module.lin.weight" in raw["state_dict"]

    m = Net()
    load_strict(m, state, p, Err, "Net")
    assert not m.training and all(torch.equal(m.state_dict()[k], ref[k]) for k in ref)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(Err, match=r"none.pth: checkpoint file not found \(needed by net\)"):
        read_state_dict(tmp_path / "none.pth", Err, "net")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(Err, match="junk.pth: cannot read checkpoint for net"):
        read_state_dict(tmp_path / "junk.pth", Err, "net")
    torch.save({"epoch": 1}, tmp_path / "meta.pth")
    with pytest.raises(Err, match="meta.pth: not a state dict of tensors"):
        read_state_dict(tmp_path / "meta.pth", Err)
    with pytest.raises(Err, match="net: invalid torch device 'nope'"):
        resolve_device("nope", Err, "net")


def test_load_strict_keys_buffers_and_shapes():
    ref = _ref_state()
    no_derived = {k: v for k, v in ref.items() if k != "derived"}
    with pytest.raises(Err, match=r"^src: does not fit Net: 1 missing keys \(e.g. \['derived'\]\), 0 unexpected"):
        load_strict(Net(), no_derived, "src", Err, "Net")
    m = Net()
    load_strict(m, no_derived, "src", Err, "Net", allow_missing_buffers=True)
    assert torch.equal(m.derived, torch.arange(4.0))  # kept its constructed value
    # parameters and running statistics stay required with allow_missing_buffers
    for key in ("lin.weight", "bn.running_var"):
        with pytest.raises(Err, match=rf"1 missing keys \(e.g. \['{key}'\]\)"):
            load_strict(Net(), {k: v for k, v in no_derived.items() if k != key}, "src", Err, "Net",
                        allow_missing_buffers=True)
    with pytest.raises(Err, match=r"0 missing keys .* 1 unexpected \(e.g. \['extra'\]\)"):
        load_strict(Net(), {**ref, "extra": torch.zeros(1)}, "src", Err, "Net")
    # key problems are reported before shape problems; a shape problem alone names the tensor
    bad = {**ref, "lin.weight": torch.zeros(5, 3)}
    with pytest.raises(Err, match=r"1 missing keys \(e.g. \['derived'\]\)"):
        load_strict(Net(), {k: v for k, v in bad.items() if k != "derived"}, "src", Err, "Net")
    with pytest.raises(Err, match=r"lin.weight has shape \(5, 3\), the model needs \(2, 3\)"):
        load_strict(Net(), bad, "src", Err, "Net")
