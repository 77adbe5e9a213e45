"""BDD100K layout: writer → files that follow the real schema → reader gives the same back."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sparseloc.datasets import Bdd100kSet, BddSample
from sparseloc.errors import InputError
from sparseloc.sim.bdd_writer import Bdd100kWriter

W, H = 64, 36


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 200  # red in RGB
    img[H // 2:, :, 1] = rng.integers(0, 255)
    return img


def _jpeg(seed: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(_image(seed), cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _mask(seed: int) -> np.ndarray:
    m = np.full((H, W), 2, np.uint8)
    m[H // 2:, 10 + seed:40] = 0
    m[H // 2:, 40:50] = 1
    return m


SAMPLES = {
    "train": [
        ("a0000001-00000001", np.array([[10.5, 3.25, 14.0, 12.0], [30.0, 1.0, 33.5, 9.75]]),
         [False, True], [True, False], ["G", "R"], {"weather": "rainy", "timeofday": "night"}),
        ("a0000002-00000002", np.zeros((0, 4)), None, None, None, None),
        ("a0000003-00000003", np.array([[1.0, 2.0, 5.0, 11.0]]), [True], None, ["Y"], {"scene": "highway"}),
    ],
    "val": [
        ("b0000001-00000001", np.array([[20.0, 2.0, 24.0, 12.0]]), None, None, ["NA"], None),
    ],
}


def write_set(out: Path) -> Path:
    w = Bdd100kWriter(out)
    for split, rows in SAMPLES.items():
        for k, (name, boxes, occ, trunc, colors, attrs) in enumerate(rows):
            w.add(split, name, _jpeg(k), _mask(k), boxes, occluded=occ, truncated=trunc,
                  colors=colors, attributes=attrs)
    w.close()
    return out


@pytest.fixture(scope="module")
def bdd(tmp_path_factory) -> Path:
    return write_set(tmp_path_factory.mktemp("bdd") / "bdd100k")


@pytest.fixture
def bdd_copy(bdd, tmp_path) -> Path:
    return Path(shutil.copytree(bdd, tmp_path / "copy"))


def test_files_follow_the_det20_schema(bdd):
    for split, rows in SAMPLES.items():
        frames = json.loads((bdd / "labels" / "det_20" / f"det_{split}.json").read_text())
        assert [f["name"] for f in frames] == [f"{r[0]}.jpg" for r in rows]
        for f, row in zip(frames, rows):
            assert set(f) == {"name", "attributes", "timestamp", "labels"}
            assert set(f["attributes"]) == {"weather", "timeofday", "scene"}
            assert f["timestamp"] == 10000
            assert len(f["labels"]) == len(row[1])
            for lab in f["labels"]:
                assert set(lab) == {"id", "category", "attributes", "box2d"}
                assert isinstance(lab["id"], str) and lab["category"] == "traffic light"
                assert set(lab["attributes"]) == {"occluded", "truncated", "trafficLightColor"}
                assert isinstance(lab["attributes"]["occluded"], bool)
                assert lab["attributes"]["trafficLightColor"] in {"G", "Y", "R", "NA"}
                assert set(lab["box2d"]) == {"x1", "y1", "x2", "y2"}
            assert (bdd / "images" / "100k" / split / f"{row[0]}.jpg").is_file()
            m = cv2.imread(str(bdd / "labels" / "drivable" / "masks" / split / f"{row[0]}.png"),
                           cv2.IMREAD_UNCHANGED)
            assert m.ndim == 2 and m.dtype == np.uint8 and set(np.unique(m)) <= {0, 1, 2}
    train = json.loads((bdd / "labels" / "det_20" / "det_train.json").read_text())
    assert [lab["id"] for f in train for lab in f["labels"]] == ["0", "1", "2"]
    assert train[0]["attributes"] == {"weather": "rainy", "timeofday": "night", "scene": "city street"}
    assert train[1]["labels"] == []


def test_read_back_equal(bdd):
    for split, rows in SAMPLES.items():
        ds = Bdd100kSet(bdd, split)
        assert len(ds) == len(rows) and ds.skipped_without_drivable == 0 and ds.masks_without_labels == 0
        for i, (name, boxes, occ, trunc, colors, attrs) in enumerate(rows):
            s = ds[i]
            assert isinstance(s, BddSample) and s.name == name
            assert s.image_path.is_absolute() and s.drivable_path.is_file()
            assert s.boxes.dtype == np.float32 and s.boxes.shape == (len(boxes), 4)
            np.testing.assert_array_equal(s.boxes, boxes.astype(np.float32))
            assert s.occluded.tolist() == (occ or [False] * len(boxes))
            assert s.truncated.tolist() == (trunc or [False] * len(boxes))
            assert s.colors == (colors or ["NA"] * len(boxes))
            assert s.attributes == {"weather": "clear", "timeofday": "daytime", "scene": "city street",
                                    **(attrs or {})}
            img = ds.load_image(i)
            assert img.shape == (H, W, 3) and img.dtype == np.uint8
            assert abs(int(img[..., 0].mean()) - 200) < 4 and img[..., 2].mean() < 8  # RGB order
            np.testing.assert_array_equal(ds.load_drivable(i), _mask(i))


def test_same_input_same_bytes(bdd, tmp_path):
    other = write_set(tmp_path / "again")

    def digest(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    assert digest(other) == digest(bdd)


def test_real_style_labels(bdd_copy):
    """Missing 'labels', other categories, masks without labels, labels without masks."""
    path = bdd_copy / "labels" / "det_20" / "det_train.json"
    frames = json.loads(path.read_text())
    del frames[1]["labels"]
    frames[0]["labels"].append({"id": "9", "category": "car", "attributes": {"occluded": False},
                                "box2d": {"x1": 0, "y1": 0, "x2": 5, "y2": 5}})
    frames[0]["labels"].append({"id": "10", "category": "drivable area", "poly2d": []})
    path.write_text(json.dumps(frames))
    (bdd_copy / "labels" / "drivable" / "masks" / "train" / "a0000003-00000003.png").unlink()
    shutil.copy(bdd_copy / "labels" / "drivable" / "masks" / "train" / "a0000001-00000001.png",
                bdd_copy / "labels" / "drivable" / "masks" / "train" / "zz-unlabelled.png")
    ds = Bdd100kSet(bdd_copy, "train")
    assert ds.names == ["a0000001-00000001", "a0000002-00000002"]
    assert ds.skipped_without_drivable == 1 and ds.masks_without_labels == 1
    assert len(ds[0]) == 2 and ds[0].colors == ["G", "R"]
    assert len(ds[1]) == 0 and ds[1].boxes.shape == (0, 4)
    every = Bdd100kSet(bdd_copy, "train", require_drivable=False)
    assert len(every) == 3 and every[2].drivable_path is None
    with pytest.raises(InputError, match="no drivable mask"):
        every.load_drivable(2)


# --------------------------------------------------------------------------- bad input


def _raises(fn, source: Path, *words: str) -> None:
    with pytest.raises(InputError) as e:
        fn()
    assert e.value.source == str(source), e.value
    for w in words:
        assert w in e.value.problem, e.value.problem


def test_missing_root_split_and_labels(bdd_copy, tmp_path):
    _raises(lambda: Bdd100kSet(tmp_path / "none", "train"), tmp_path / "none", "not found")
    _raises(lambda: Bdd100kSet(bdd_copy, "test"), bdd_copy / "images" / "100k" / "test", "split")
    det = bdd_copy / "labels" / "det_20" / "det_val.json"
    det.unlink()
    _raises(lambda: Bdd100kSet(bdd_copy, "val"), det, "not found")
    shutil.rmtree(bdd_copy / "labels" / "drivable")
    _raises(lambda: Bdd100kSet(bdd_copy, "train"), bdd_copy / "labels" / "drivable" / "masks" / "train",
            "drivable")
    assert len(Bdd100kSet(bdd_copy, "train", require_drivable=False)) == 3


def test_malformed_labels(bdd_copy):
    det = bdd_copy / "labels" / "det_20" / "det_train.json"
    det.write_text(det.read_text()[:-30])
    _raises(lambda: Bdd100kSet(bdd_copy, "train"), det, "malformed JSON")
    det.write_text(json.dumps([{"name": "a0000001-00000001.jpg", "labels": [
        {"id": "0", "category": "traffic light", "box2d": {"x1": 5, "y1": 0, "x2": 1, "y2": 4}}]}]))
    _raises(lambda: Bdd100kSet(bdd_copy, "train"), det, "frame 0", "box2d")


def test_missing_image_named_in_labels(bdd_copy):
    (bdd_copy / "images" / "100k" / "train" / "a0000002-00000002.jpg").unlink()
    _raises(lambda: Bdd100kSet(bdd_copy, "train"), bdd_copy / "images" / "100k" / "train",
            "a0000002-00000002.jpg", "missing")


def test_corrupt_and_truncated_images(bdd_copy):
    ds = Bdd100kSet(bdd_copy, "train")
    p = ds[0].image_path
    p.write_bytes(b"\xff\xd8 this is not really a jpeg \xff\xd9")
    _raises(lambda: ds.load_image(0), p, "corrupt")
    good = _jpeg(1)
    ds[1].image_path.write_bytes(good[: len(good) // 2])
    _raises(lambda: ds.load_image(1), ds[1].image_path, "truncated")


def test_bad_mask_values_and_size(bdd_copy):
    ds = Bdd100kSet(bdd_copy, "train")
    bad = _mask(0)
    bad[0, 0] = 7
    cv2.imwrite(str(ds[0].drivable_path), bad)
    _raises(lambda: ds.load_drivable(0), ds[0].drivable_path, "0, 1 or 2", "7")
    cv2.imwrite(str(ds[1].drivable_path), np.zeros((H, W + 2), np.uint8))
    _raises(lambda: ds.load_drivable(1), ds[1].drivable_path, f"{W + 2}x{H}", f"{W}x{H}")
    ds[2].drivable_path.write_bytes(b"garbage")
    _raises(lambda: ds.load_drivable(2), ds[2].drivable_path, "corrupt")


def test_writer_checks_its_input(tmp_path):
    w = Bdd100kWriter(tmp_path / "o")
    with pytest.raises(ValueError, match="0, 1 or 2"):
        w.add("train", "x", _jpeg(0), np.full((H, W), 3, np.uint8), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="mask is"):
        w.add("train", "x", _jpeg(0), np.zeros((H + 1, W), np.uint8), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="colors"):
        w.add("train", "x", _jpeg(0), _mask(0), np.zeros((1, 4)), colors=["blue"])
    with pytest.raises(ValueError, match="weather"):
        w.add("train", "x", _jpeg(0), _mask(0), np.zeros((0, 4)), attributes={"weather": "sunny"})
    with pytest.raises(ValueError, match="stem"):
        w.add("train", "x.jpg", _jpeg(0), _mask(0), np.zeros((0, 4)))
    w.add("train", "x", _jpeg(0), _mask(0), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="already"):
        w.add("train", "x", _jpeg(0), _mask(0), np.zeros((0, 4)))
    # nothing but images and masks until close(): an interrupted run has no labels file
    assert not (tmp_path / "o" / "labels" / "det_20").exists()
    with pytest.raises(InputError, match="not found"):
        Bdd100kSet(tmp_path / "o", "train")
    w.close()
    assert len(Bdd100kSet(tmp_path / "o", "train")) == 1
    with pytest.raises(FileExistsError):
        Bdd100kWriter(tmp_path / "o")
    Bdd100kWriter(tmp_path / "o", overwrite=True)
    assert not (tmp_path / "o" / "labels" / "det_20" / "det_train.json").exists()
