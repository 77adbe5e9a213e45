"""How strongly each task pulls on the shared backbone: gradient norms of L_sem and of
det_weight · L_det (and of each detection term) over the trunk + FPN parameters, on a few
training batches of a BDD100K-layout folder (:func:`sparseloc.perception.train.task_gradient_norms`).

AdamW normalises each parameter's step by the running size of its whole gradient, so a task
whose share is ten times the other's effectively trains the shared features alone (see the
README, The perception network: task balance).

Usage: python benchmarks/bench_task_balance.py --data DIR [--checkpoint C] [--det-weight 1 15]
       [--batches 4] [--lambda-kl 1]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from sparseloc.perception import DEFAULT_CHECKPOINT
from sparseloc.perception.data import BddPerceptionDataset, collate
from sparseloc.perception.inference import Perception
from sparseloc.perception.train import DET_LOSS_KEYS, task_gradient_norms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="BDD100K-layout folder with a train split")
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--det-weight", type=float, nargs="+", default=[1.0, 15.0])
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--lambda-kl", type=float, default=1.0)
    args = ap.parse_args()
    torch.manual_seed(0)
    model = Perception.from_checkpoint(args.checkpoint).model.float()
    model.train()
    cfg = model.cfg
    ds = BddPerceptionDataset(args.data, "train", (cfg.input.height, cfg.input.width))
    print(f"checkpoint {args.checkpoint}, {args.batches} batches of {args.batch_size} from {args.data}")
    batches = [collate([ds[i] for i in range(b * args.batch_size, (b + 1) * args.batch_size)])
               for b in range(args.batches)]
    for w in args.det_weight:
        rows = []
        for b, (images, targets) in enumerate(batches):
            torch.manual_seed(b)                     # the same RoI sampling for every weight
            rows.append(task_gradient_norms(model, images, targets, args.lambda_kl, w))
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        ratio = np.median([r["detection"] / max(r["semantic"], 1e-12) for r in rows])
        terms = ", ".join(f"{k.removeprefix('loss_')} {mean[k]:.3f}" for k in DET_LOSS_KEYS)
        print(f"det_weight {w:g}: |grad| semantic {mean['semantic']:.3f}, detection {mean['detection']:.3f} "
              f"(median ratio {ratio:.1f}x; {terms})")


if __name__ == "__main__":
    main()
