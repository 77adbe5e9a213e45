"""Short training probes behind docs/perception.md (run from the repository root).

  python docs/scripts/perception_probes.py evidence DATA OUT   # raw calibration: ReLU vs exp evidence, KL on/off
  python docs/scripts/perception_probes.py roi-scores CKPT DATA   # box classifier on lights vs background, FPN sizes
  python docs/scripts/perception_probes.py ence-bins DATA [--checkpoint CKPT]
      # the ENCE and its floor over 5-20 σ bins of equal count and of equal width, shipped and raw
  python docs/scripts/perception_probes.py tuning d11 d12 --checkpoint CKPT [--starts 0 1]
      # the D+ and D pose graphs with a network on the tuning drives, several starts each
  python docs/scripts/perception_probes.py confusion DATA [--checkpoint CKPT]
      # drivable-area confusion (label x arg-max), near label edges (< 3 px) and away from them

DATA: `sparseloc simulate perception --out DATA --images 2000 --seed 5 --images-per-city 50`.
Each variant trains the `cpu` preset (ImageNet-pretrained Lite0) at 320x180 on the first
``--images`` images of each split for ``--epochs`` epochs, the KL weight reaching its maximum
after half an epoch, and prints the validation row of its last epoch (ECE before any
recalibration) with the evidence scale the post-hoc fit then chose (1 = calibrated as trained).

Tuning drives: `sparseloc simulate drive --seed 11|12 --length-km 1.2 --out d11|d12`. ``tuning``
runs the network once per frame and the D+ / D localizers from each start (``seed`` of the
initial-pose noise and of the emulated odometry).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import torch

from sparseloc.perception.checkpoint import load_checkpoint_dict
from sparseloc.perception.config import load_config, override
from sparseloc.perception.train import train
from sparseloc.perception.train_config import load_train_config
from sparseloc.threads import set_threads

#: name → (evidence activation, KL maximum)
EVIDENCE_VARIANTS = {
    "relu_kl1": ("relu", 1.0),
    "exp_kl1": ("exp", 1.0),
    "relu_kl0": ("relu", 0.0),
}


def evidence(args) -> None:
    base = load_config("cpu")
    tc = load_train_config("cpu")
    rows = {}
    for name in args.variants:
        act, kl_max = EVIDENCE_VARIANTS[name]
        cfg = override(base, {"input.height": 180, "input.width": 320, "semantic.evidence": act})
        run = Path(args.out) / name
        train(args.data, cfg, run, epochs=args.epochs, seed=0, max_images=args.images, progress=False,
              train_config={**tc.__dict__, "epochs": args.epochs, "kl_epochs": 0.5, "kl_max": kl_max,
                            "warmup_iters": 20, "num_workers": 0})
        with open(run / "metrics.csv") as f:
            last = list(csv.DictReader(f))[-1]
        rc = load_checkpoint_dict(run / "checkpoint.pt", map_location="cpu").get("recalibration") or {}
        rows[name] = {"miou": round(float(last["val_miou"]), 3), "ap50": round(float(last["val_ap50"]), 3),
                      "ece_raw": round(float(last["val_ece"]), 4),
                      "evidence_scale": rc.get("evidence_scale"), "seconds": round(float(last["seconds"]))}
        print(name, json.dumps(rows[name]), flush=True)
    print(json.dumps(rows))


def tuning(args) -> None:
    from sparseloc.backend.localizer import LocalizerConfig
    from sparseloc.datasets import read_lyft_sequence
    from sparseloc.maps import MapIndex, read_map
    from sparseloc.run import NetworkPerception, localize_sequence_multi

    net = NetworkPerception(args.checkpoint)
    out = {}
    for drive in args.drives:
        seq = read_lyft_sequence(drive)
        hd, _ = read_map(seq.map_path, None, seq.map_origin)
        index = MapIndex(hd)
        cache: dict[int, object] = {}

        def perceive(k, path):
            if k not in cache:
                cache[k] = net(k, path)
            return cache[k]

        for start in args.starts:
            res = localize_sequence_multi(seq, hd, perceive, {c: LocalizerConfig(costmap=c) for c in ("d+", "d")},
                                          seed=start, index=index, progress=False)
            for c, r in res.items():
                row = {"mae_lat": round(r.metrics["mae"]["lat"], 3), "mae_lon": round(r.metrics["mae"]["lon"], 3),
                       "mae_yaw_deg": round(r.metrics["mae"]["yaw"], 3), "max_lat": round(r.metrics["max_lat"], 2)}
                out[f"{Path(drive).name} start {start} {c}"] = row
                print(Path(drive).name, start, c, json.dumps(row), flush=True)
    print(json.dumps(out))


def roi_scores(args) -> None:
    """The RoI classifier's light probability for proposals on a light (IoU ≥ 0.5) and on
    background (IoU < 0.2), on every 4th of the first 120 val images, and the FPN outputs' size."""
    import torch.nn.functional as F
    from torchvision.models.detection.image_list import ImageList
    from torchvision.ops import box_iou

    from sparseloc.perception.data import BddPerceptionDataset
    from sparseloc.perception.inference import Perception

    m = Perception.from_checkpoint(args.checkpoint).model.eval()
    hw = (m.cfg.input.height, m.cfg.input.width)
    ds = BddPerceptionDataset(args.data, "val", hw, augment=False, max_images=120)
    pos, neg, fpn, sizes = [], [], [], []
    with torch.no_grad():
        for i in range(0, len(ds), 4):
            img, t = ds[i]
            if not len(t["boxes"]):
                continue
            x = (img[None] - m.mean) / m.std
            f = m.backbone(x)
            fpn.append(float(f["0"].abs().mean()))
            props, _ = m.rpn(ImageList(x, [hw]), f)
            p = props[0]
            logits, _ = m.roi_heads.box_predictor(m.roi_heads.box_head(m.roi_heads.box_roi_pool(f, [p], [hw])))
            prob = F.softmax(logits, -1)[:, 1]
            iou = box_iou(p, t["boxes"]).max(1).values
            pos += prob[iou >= 0.5].tolist()
            neg += prob[iou < 0.2].tolist()
            sizes.append(p[:20, 2:] - p[:20, :2])
    sizes = torch.cat(sizes)
    print(json.dumps({"on_lights": {"n": len(pos), "mean": round(sum(pos) / max(len(pos), 1), 3),
                                    "distinct": len({round(v, 6) for v in pos})},
                      "background": {"n": len(neg), "mean": round(sum(neg) / max(len(neg), 1), 3),
                                     "share_above_0.2": round(sum(v > 0.2 for v in neg) / max(len(neg), 1), 3)},
                      "fpn_stride4_mean_abs": round(sum(fpn) / len(fpn), 1),
                      "top_proposal_sizes_distinct": int(len(torch.unique(sizes.round(decimals=2), dim=0)))}))


def ence_bins(args) -> None:
    """One pass over the val split (as shipped, then without the recalibration); the ENCE and
    the floor of a calibrated predictor with the same σ's under both binnings and J bins."""
    from torch.utils.data import DataLoader

    from sparseloc.perception import DEFAULT_CHECKPOINT
    from sparseloc.perception.data import BddPerceptionDataset, collate
    from sparseloc.perception.inference import Perception
    from sparseloc.perception.recalibration import Recalibration
    from sparseloc.perception.validation import accumulate

    net = Perception.from_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT)
    ds = BddPerceptionDataset(args.data, "val", net.input_hw, augment=False)
    loader = DataLoader(ds, batch_size=net.batch_size, shuffle=False, collate_fn=collate)
    for name in ("shipped", "raw"):
        if name == "raw":
            net.model.recalibration = Recalibration()
        enc = accumulate(net.model, loader, net.device).ence
        print(f"{name}: {enc.n} matched box coordinates")
        for binning in ("quantile", "uniform"):
            for J in (5, 10, 15, 20):
                e = enc.rebinned(binning)
                e.n_bins = J
                print(f"  {binning:8s} J={J:2d}  ENCE {100 * e.ence:5.1f} %  if calibrated {100 * e.ence_floor():5.1f} %",
                      flush=True)


def confusion(args) -> None:
    """The val split's drivable-area confusion matrix (rows: label, columns: the network's
    arg-max; direct, alternative, background) and the IoU per class, over all pixels and split
    by the distance to the nearest label edge (< 3 px / ≥ 3 px): where the classes are confused."""
    import numpy as np
    from scipy import ndimage

    from sparseloc.perception import DEFAULT_CHECKPOINT
    from sparseloc.perception.calibration import SegmentationIoU
    from sparseloc.perception.data import IGNORE_INDEX, BddPerceptionDataset
    from sparseloc.perception.inference import Perception

    net = Perception.from_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT)
    ds = BddPerceptionDataset(args.data, "val", net.input_hw, augment=False)
    parts = {"all": SegmentationIoU(), "edge<3px": SegmentationIoU(), "edge>=3px": SegmentationIoU()}
    for i in range(len(ds)):
        image, target = ds[i]
        lab = target["drivable"].numpy()
        pred = net.predict(image[None])[0].labels
        edge = np.zeros(lab.shape, bool)
        edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
        edge[1:, :] |= lab[1:, :] != lab[:-1, :]
        near = ndimage.distance_transform_edt(~edge) < 3
        parts["all"].update(pred, lab, ignore_index=IGNORE_INDEX)
        parts["edge<3px"].update(pred, np.where(near, lab, IGNORE_INDEX), ignore_index=IGNORE_INDEX)
        parts["edge>=3px"].update(pred, np.where(near, IGNORE_INDEX, lab), ignore_index=IGNORE_INDEX)
    for name, seg in parts.items():
        c, iou = seg.confusion, seg.iou()
        print(f"{name}: {c.sum()} px, IoU direct {iou[0]:.3f} alternative {iou[1]:.3f} background {iou[2]:.3f}"
              f" (mIoU {seg.miou():.3f}); confusion (rows label, columns arg-max), % of the pixels:")
        for k, row in zip(("direct", "alternative", "background"), c):
            print(f"  {k:12s}" + "".join(f"{100 * v / c.sum():8.2f}" for v in row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("evidence")
    e.add_argument("data")
    e.add_argument("out")
    e.add_argument("--images", type=int, default=320)
    e.add_argument("--epochs", type=int, default=2)
    e.add_argument("--variants", nargs="+", default=list(EVIDENCE_VARIANTS), choices=list(EVIDENCE_VARIANTS))
    e.add_argument("--threads", type=int, default=2)
    r = sub.add_parser("roi-scores")
    r.add_argument("checkpoint")
    r.add_argument("data")
    r.add_argument("--threads", type=int, default=2)
    b = sub.add_parser("ence-bins")
    b.add_argument("data")
    b.add_argument("--checkpoint", default=None)
    b.add_argument("--threads", type=int, default=2)
    c = sub.add_parser("confusion")
    c.add_argument("data")
    c.add_argument("--checkpoint", default=None)
    c.add_argument("--threads", type=int, default=2)
    t = sub.add_parser("tuning")
    t.add_argument("drives", nargs="+")
    t.add_argument("--checkpoint", required=True)
    t.add_argument("--starts", type=int, nargs="+", default=[0, 1])
    t.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    set_threads(args.threads)
    torch.manual_seed(0)
    {"evidence": evidence, "tuning": tuning, "roi-scores": roi_scores, "ence-bins": ence_bins,
     "confusion": confusion}[args.cmd](args)


if __name__ == "__main__":
    main()
