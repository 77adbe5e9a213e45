"""Clear errors from :class:`Perception`: unreadable images, images of another size or kind, and
missing or mismatched checkpoints each raise an InputError naming the input and the problem."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from sparseloc.errors import InputError
from sparseloc.perception.config import load_config, override
from sparseloc.perception.inference import ImageError, Perception
from sparseloc.perception.model import EvidentialMultiTaskNet
from sparseloc.perception.checkpoint import CHECKPOINT_FORMAT, config_to_dict

from conftest import tiny_network

W, H = 128, 72


def tiny_cfg(**extra):
    return override(load_config("cpu_b0"), tiny_network(H, W, **extra))


def write_checkpoint(path, cfg, model=None, **changes):
    """A checkpoint as :func:`sparseloc.perception.train.train` writes it (without the optimizer)."""
    torch.manual_seed(0)
    model = EvidentialMultiTaskNet(cfg) if model is None else model
    state = {"format": CHECKPOINT_FORMAT, "model": model.state_dict(), "epoch": 1, "iteration": 1,
             "config": config_to_dict(cfg), "semantic_classes": ["direct", "alternative", "background"],
             **changes}
    torch.save(state, path)
    return path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "checkpoint.pt", tiny_cfg())


@pytest.fixture(scope="module")
def net(ckpt):
    return Perception.from_checkpoint(ckpt)


def image(h=H, w=W, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


# --------------------------------------------------------------------------- image files


def test_image_files_are_read_as_rgb(net, tmp_path):
    img = image(90, 160)
    path = tmp_path / "frame.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    from_file, from_array = net.predict([path, img])
    assert from_file.size == (160, 90)
    np.testing.assert_allclose(from_file.probs, from_array.probs, atol=1e-6)


@pytest.mark.parametrize("name, data, what", [
    ("broken.jpg", b"\xff\xd8\xff\xe0" + b"\x00garbage" * 50 + b"\xff\xd9", "unreadable or corrupt"),
    ("truncated.jpg", None, "truncated"),
    ("notes.txt", b"not an image at all\n", "unreadable or corrupt"),
    ("empty.png", b"", "unreadable or corrupt"),
])
def test_unreadable_image_file(net, tmp_path, name, data, what):
    path = tmp_path / name
    if data is None:
        ok, jpg = cv2.imencode(".jpg", image())
        data = jpg.tobytes()[: len(jpg) // 2]
    path.write_bytes(data)
    with pytest.raises(InputError, match=rf"{name}: .*{what}.* \(image 1\)"):
        net.predict([image(), path])


def test_missing_image_file(net, tmp_path):
    with pytest.raises(InputError, match="nothere.jpg.*not found"):
        net.predict([str(tmp_path / "nothere.jpg")])


def test_single_path_or_array_not_in_a_list(net, tmp_path):
    with pytest.raises(InputError, match="wrap it in a list"):
        net.predict(str(tmp_path / "a.jpg"))
    with pytest.raises(InputError, match="not one array"):
        net.predict(image())


# --------------------------------------------------------------------------- arrays and tensors


@pytest.mark.parametrize("bad, what", [
    (np.zeros((H, W), np.uint8), r"image 1: has 1 channel"),
    (np.zeros((H, W, 4), np.uint8), r"image 1: has 4 channel"),
    (np.zeros((H, W, 3), np.float32), r"image 1: has dtype float32; need uint8"),
    (np.full((H, W, 3), np.nan, np.float32), r"image 1: has dtype float32 with NaN"),
    (np.zeros((H, W, 3), np.uint16), r"image 1: has dtype uint16"),
    (np.zeros((1, W, 3), np.uint8), r"image 1: is too small"),
    ([[0, 0, 0]], r"image 1: is a list"),
])
def test_bad_arrays_name_the_image(net, bad, what):
    with pytest.raises(ImageError, match=what) as e:
        net.predict([image(), bad])
    assert isinstance(e.value, InputError) and isinstance(e.value, ValueError)
    assert e.value.source == "image 1"


@pytest.mark.parametrize("bad, what", [
    (torch.zeros(2, 4, H, W), r"\(B,3,H,W\)"),
    (torch.zeros(0, 3, H, W), "empty"),
    (torch.zeros(2, 3, H, W, dtype=torch.int32), "dtype torch.int32"),
    (torch.stack([torch.zeros(3, H, W), torch.full((3, H, W), float("nan"))]), r"image\(s\) 1 hold NaN"),
    (torch.stack([torch.zeros(3, H, W), torch.full((3, H, W), 2.0)]), r"image\(s\) 1 have values outside"),
])
def test_bad_tensors(net, bad, what):
    with pytest.raises(ImageError, match=f"image tensor: .*{what}"):
        net.predict(bad)


# --------------------------------------------------------------------------- sizes


def test_sizes_may_differ_unless_declared(net):
    imgs = [image(), image(90, 160), image(50, 70)]
    outs = net.predict(imgs)
    assert [o.size for o in outs] == [(W, H), (160, 90), (70, 50)]
    with pytest.raises(ImageError, match="image 1: is 160x90 .* declared 128x72"):
        net.predict(imgs, expected_hw=(H, W))
    out = net.predict([image(90, 160)], expected_hw=(90, 160))[0]
    assert out.size == (160, 90)


def test_declared_size_names_the_file(net, tmp_path):
    path = tmp_path / "cam0_000001.png"
    assert cv2.imwrite(str(path), image(60, 100))
    with pytest.raises(InputError, match="cam0_000001.png: is 100x60 .* declared 640x360"):
        net.predict([path], expected_hw=(360, 640))


def test_declared_size_tensor(net):
    with pytest.raises(ImageError, match="image tensor: images are 128x72 .* declared 640x360"):
        net.predict(torch.zeros(1, 3, H, W, dtype=torch.uint8), expected_hw=(360, 640))


def test_bad_expected_hw(net):
    with pytest.raises(ValueError, match="expected_hw"):
        net.predict([image()], expected_hw=(0, 640))


# --------------------------------------------------------------------------- checkpoints


def test_missing_checkpoint(tmp_path):
    with pytest.raises(InputError, match="missing.pt: checkpoint not found"):
        Perception.from_checkpoint(tmp_path / "missing.pt")


def test_run_folder_instead_of_checkpoint(tmp_path, ckpt):
    with pytest.raises(InputError, match="is a folder.*did you mean .*checkpoint.pt"):
        Perception.from_checkpoint(ckpt.parent)
    with pytest.raises(InputError, match="is a folder, not a checkpoint file$"):
        Perception.from_checkpoint(tmp_path)


def test_files_that_are_not_checkpoints(tmp_path):
    text = tmp_path / "readme.pt"
    text.write_text("hello")
    with pytest.raises(InputError, match="readme.pt: not a readable torch checkpoint"):
        Perception.from_checkpoint(text)
    plain = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(3)}, plain)
    with pytest.raises(InputError, match="weights.pt: not a sparseloc perception checkpoint"):
        Perception.from_checkpoint(plain)


def test_weights_of_another_preset(tmp_path):
    other = EvidentialMultiTaskNet(tiny_cfg(**{"fpn.channels": 24}))
    path = write_checkpoint(tmp_path / "other.pt", tiny_cfg(), model=other)
    with pytest.raises(InputError, match=r"other.pt: weights do not fit the architecture.*16 FPN channels.*"
                                         r"tensor\(s\) of another shape.*another preset") as e:
        Perception.from_checkpoint(path)
    assert "(24," in str(e.value) and "(16," in str(e.value)


def test_weights_of_another_backbone(tmp_path):
    other = EvidentialMultiTaskNet(tiny_cfg(**{"backbone.name": "efficientnet_b1"}))
    path = write_checkpoint(tmp_path / "b1.pt", tiny_cfg(), model=other)
    with pytest.raises(InputError, match=r"b1.pt: weights do not fit.*efficientnet_b0.*unexpected"):
        Perception.from_checkpoint(path)


def test_model_entry_not_a_state_dict(tmp_path):
    path = write_checkpoint(tmp_path / "odd.pt", tiny_cfg())
    state = torch.load(path, weights_only=True)
    state["model"] = [1, 2, 3]
    torch.save(state, path)
    with pytest.raises(InputError, match="odd.pt: .*not a state dict"):
        Perception.from_checkpoint(path)


def test_invalid_config_in_checkpoint(tmp_path):
    cfg = tiny_cfg()
    bad = config_to_dict(cfg)
    bad["semantic"]["mode"] = "bogus"
    path = write_checkpoint(tmp_path / "badcfg.pt", cfg, config=bad)
    with pytest.raises(InputError, match="badcfg.pt: checkpoint holds an invalid perception config"):
        Perception.from_checkpoint(path)


def test_backbone_init_weights_need_not_exist(tmp_path):
    """The checkpoint holds every weight: the ImageNet file it was initialised from is not read."""
    cfg = tiny_cfg()
    d = config_to_dict(cfg)
    d["backbone"]["weights"] = str(tmp_path / "gone" / "efficientnet_b0.pth")
    path = write_checkpoint(tmp_path / "moved.pt", cfg, config=d)
    p = Perception.from_checkpoint(path)
    assert p.cfg.backbone.weights is None
    assert dataclasses.replace(p.cfg, backbone=cfg.backbone) == cfg
