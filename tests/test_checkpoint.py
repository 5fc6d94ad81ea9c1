import logging
import os

import numpy as np
import pytest
import torch
from torch import nn

import pcdet_bevmae
from pcdet_bevmae.checkpoints import files as ckpt
from pcdet_bevmae.transfer import load_pretrained
from pcdet_bevmae.checkpoints.files import (
    CheckpointError, checkpoint_files, checkpoint_state, find_resume_checkpoint, load_checkpoint,
    load_model_state, prune_checkpoints, save_checkpoint,
)


def trained(seed=0):
    torch.manual_seed(seed)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4), nn.Linear(4, 1))
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model(torch.randn(6, 3)).sum().backward()
    opt.step()
    return model, opt


def tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from tensors(v)


def write(tmp_path, name, epoch, it, seed=0):
    model, opt = trained(seed)
    path = os.path.join(tmp_path, name)
    save_checkpoint(checkpoint_state(model, opt, epoch=epoch, it=it), path)
    return path


def test_round_trip_weights_only(tmp_path):
    model, opt = trained()
    state = checkpoint_state(nn.DataParallel(model), opt, epoch=np.int64(3), it=np.int64(120))
    assert set(state) == {"epoch", "it", "model_state", "optimizer_state", "version", "config", "used_feature_list",
                          "encoder_class", "package_version"}
    assert state["config"] is None and state["used_feature_list"] is None and state["encoder_class"] is None
    path = tmp_path / "checkpoint_epoch_3.pth"
    save_checkpoint(state, path)

    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["epoch"] == 3 and type(raw["epoch"]) is int
    assert raw["it"] == 120 and type(raw["it"]) is int
    assert raw["version"] == "pcdet_bevmae+" + pcdet_bevmae.__version__
    assert set(raw["model_state"]) == set(model.state_dict())  # no "module." prefix
    for t in tensors(raw):
        assert t.device.type == "cpu" and not t.requires_grad

    model2, opt2 = trained(seed=1)
    load_model_state(model2, load_checkpoint(path)["model_state"])
    opt2.load_state_dict(raw["optimizer_state"])
    for key, value in model.state_dict().items():
        torch.testing.assert_close(model2.state_dict()[key], value, rtol=0, atol=0)
    for p, p2 in zip(model.parameters(), model2.parameters()):
        torch.testing.assert_close(opt2.state[p2]["exp_avg"], opt.state[p]["exp_avg"], rtol=0, atol=0)
        torch.testing.assert_close(opt2.state[p2]["exp_avg_sq"], opt.state[p]["exp_avg_sq"], rtol=0, atol=0)
    assert checkpoint_state(model)["optimizer_state"] is None


def test_failed_save_keeps_previous_file_and_no_temp(tmp_path, monkeypatch):
    path = write(tmp_path, "checkpoint_epoch_1.pth", 1, 10)
    before = open(path, "rb").read()

    def broken_save(obj, f, *args, **kwargs):
        f.write(b"PK\x03\x04 half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    model, opt = trained(seed=2)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(checkpoint_state(model, opt, 2, 20), path)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["checkpoint_epoch_1.pth"]
    assert open(path, "rb").read() == before
    assert load_checkpoint(path)["epoch"] == 1


def test_truncated_and_missing_files(tmp_path):
    path = write(tmp_path, "checkpoint_epoch_1.pth", 1, 10)
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert path in str(err.value) and err.value.filename == path
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        load_checkpoint(tmp_path / "nope.pth")
    torch.save({"weights": torch.ones(1)}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="model_state"):
        load_checkpoint(tmp_path / "other.pth")


def test_find_resume_skips_truncated_newest(tmp_path, caplog):
    assert find_resume_checkpoint(tmp_path) == (None, None)
    write(tmp_path, "checkpoint_epoch_1.pth", 1, 10)
    good = write(tmp_path, "checkpoint_epoch_2.pth", 2, 20)
    bad = write(tmp_path, "checkpoint_epoch_3.pth", 3, 30)
    with open(bad, "r+b") as f:
        f.truncate(100)
    with caplog.at_level(logging.WARNING):
        path, state = find_resume_checkpoint(tmp_path)
    assert path == good and state["epoch"] == 2
    assert any(r.levelno == logging.WARNING and bad in r.getMessage() for r in caplog.records)

    # only checkpoint_epoch_<N>.pth files are candidates, whatever another file in the folder holds
    write(tmp_path, "latest_model.pth", 9, 90)
    assert find_resume_checkpoint(tmp_path)[0] == good


def test_checkpoint_files_order_and_prune(tmp_path):
    for n in (1, 2, 9, 10, 11):
        (tmp_path / f"checkpoint_epoch_{n}.pth").write_bytes(b"x")
    (tmp_path / "latest_model.pth").write_bytes(b"x")
    (tmp_path / ".checkpoint_epoch_12.pth.abc.tmp").write_bytes(b"x")
    names = [os.path.basename(p) for p in checkpoint_files(tmp_path)]
    assert names == [f"checkpoint_epoch_{n}.pth" for n in (11, 10, 9, 2, 1)]

    removed = prune_checkpoints(tmp_path, max_keep=3)
    assert sorted(os.path.basename(p) for p in removed) == [f"checkpoint_epoch_{n}.pth" for n in (1, 2, 9)]
    names = [os.path.basename(p) for p in checkpoint_files(tmp_path)]
    assert names == ["checkpoint_epoch_11.pth", "checkpoint_epoch_10.pth"]
    write(tmp_path, "checkpoint_epoch_12.pth", 12, 120)
    assert len(checkpoint_files(tmp_path)) == 3
    assert (tmp_path / "latest_model.pth").exists()


class Net(nn.Module):
    def __init__(self, head_out=2, extra=None):
        super().__init__()
        self.backbone_3d = nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8))
        self.head = nn.Linear(8, head_out)
        if extra:
            setattr(self, extra, nn.Linear(2, 2))


def test_load_pretrained_report_and_strict(tmp_path, caplog):
    torch.manual_seed(0)
    source = Net(head_out=2, extra="decoder")
    path = tmp_path / "pretrained.pth"
    save_checkpoint(checkpoint_state(source, epoch=0, it=0), path)

    target = Net(head_out=3, extra="neck")
    head_before = target.head.weight.detach().clone()
    with caplog.at_level(logging.INFO):
        report = load_pretrained(target, path, policy="report", prefixes=None)
    messages = [r.getMessage() for r in caplog.records]

    backbone_keys = [k for k in source.state_dict() if k.startswith("backbone_3d.")]
    assert len(backbone_keys) == 7  # linear w/b + bn w/b/mean/var/num_batches_tracked
    assert report.loaded == backbone_keys
    assert report.mismatched == [("head.weight", (3, 8), (2, 8)), ("head.bias", (3,), (2,))]
    assert report.missing == ["neck.weight", "neck.bias"]
    assert report.unexpected == ["decoder.weight", "decoder.bias"]
    assert report.per_prefix == {"backbone_3d": (7, 7), "head": (0, 2), "neck": (0, 2)}
    assert "backbone_3d: 7/7" in messages and "head: 0/2" in messages
    assert "==> Done (loaded 7/11)" in messages
    assert any("head.weight" in m and "(3, 8)" in m and "(2, 8)" in m for m in messages)
    for key in backbone_keys:
        torch.testing.assert_close(target.state_dict()[key], source.state_dict()[key], rtol=0, atol=0)
    torch.testing.assert_close(target.head.weight.detach(), head_before, rtol=0, atol=0)

    fresh = Net(head_out=3)
    fresh_backbone = fresh.backbone_3d[0].weight.detach().clone()
    with pytest.raises(ValueError) as err:
        load_pretrained(fresh, path, policy="strict", prefixes=None)
    message = str(err.value)
    assert "head.weight" in message and "(3, 8)" in message and "(2, 8)" in message
    assert "head.bias" in message and "backbone_3d" not in message
    # Strict failure leaves the model untouched.
    torch.testing.assert_close(fresh.backbone_3d[0].weight.detach(), fresh_backbone, rtol=0, atol=0)

    report = load_pretrained(fresh, path, policy="strict", prefixes=["backbone_3d"])
    assert report.per_prefix == {"backbone_3d": (7, 7)}


def test_load_pretrained_bare_state_dict(tmp_path):
    source = Net()
    torch.save(source.state_dict(), tmp_path / "bare.pth")
    target = Net()
    report = load_pretrained(target, tmp_path / "bare.pth", policy="strict", prefixes=None)
    assert len(report.loaded) == len(target.state_dict())
    torch.testing.assert_close(target.head.weight, source.head.weight, rtol=0, atol=0)


def test_checkpoint_state_rejects_unpicklable_values():
    class Odd(nn.Module):
        def get_extra_state(self):
            return object()

    with pytest.raises(TypeError, match="model_state"):
        checkpoint_state(Odd())
    plain = ckpt._plain({"a": (np.float32(0.5), [np.int64(2)])}, "x")
    assert plain == {"a": (0.5, [2])}
    assert type(plain["a"][0]) is float and type(plain["a"][1][0]) is int


def test_checkpoint_carries_the_resolved_config_as_plain_values(tmp_path):
    """An EasyDict config with numpy values and a Path goes in as plain dicts / lists / str; weights_only reads it."""
    from pathlib import Path

    from easydict import EasyDict

    cfg = EasyDict({"ROOT_DIR": Path("/some/where"), "CLASS_NAMES": ("car",),
                    "DATA_CONFIG": {"VOXEL": np.array([0.1, 0.2]), "N": np.int64(7),
                                    "POINT_FEATURE_ENCODING": {"used_feature_list": ["x", "y", "z", "intensity"]}},
                    "MODEL": {"BACKBONE_3D": {"NAME": "VoxelBackBone8x"}}})
    model, opt = trained()
    model.backbone_3d = nn.Identity()  # the encoder class is read from the model first
    path = tmp_path / "c.pth"
    save_checkpoint(checkpoint_state(model, opt, 1, 2, cfg=cfg), path)
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert raw["config"] == {"ROOT_DIR": "/some/where", "CLASS_NAMES": ["car"],
                             "DATA_CONFIG": {"VOXEL": [0.1, 0.2], "N": 7,
                                             "POINT_FEATURE_ENCODING": {"used_feature_list": ["x", "y", "z",
                                                                                              "intensity"]}},
                             "MODEL": {"BACKBONE_3D": {"NAME": "VoxelBackBone8x"}}}
    assert type(raw["config"]) is dict and type(raw["config"]["DATA_CONFIG"]["N"]) is int
    assert raw["used_feature_list"] == ["x", "y", "z", "intensity"]
    assert raw["encoder_class"] == "Identity" and raw["package_version"] == pcdet_bevmae.__version__
    del model.backbone_3d
    assert checkpoint_state(model, cfg=cfg)["encoder_class"] == "VoxelBackBone8x"  # else the config's name


def test_load_pretrained_names_the_policies(tmp_path):
    path = tmp_path / "net.pth"
    save_checkpoint(checkpoint_state(Net(), epoch=0, it=0), path)
    with pytest.raises(ValueError, match="policy 'loose'"):
        load_pretrained(Net(), path, policy="loose")
