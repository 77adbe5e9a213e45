"""Distributed (DDP) training through torchrun: two CPU processes with the gloo backend on the tiny
network and data set of ``test_perception_train``.

The run is launched as ``python -m torch.distributed.run --nproc_per_node=2 launcher.py train …``;
the launcher (written here, not part of the library) records which training images each process
loaded and a hash of its final weights, then runs ``python -m sparseloc`` unchanged."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from sparseloc.perception.data import BddPerceptionDataset, collate
from sparseloc.perception.inference import Perception
from sparseloc.perception.recalibration import Recalibration
from sparseloc.perception.distributed import distributed_env
from sparseloc.perception.train import epoch_seed, evaluate
from test_perception_train import make_set, write_tiny_preset

EPOCHS, SEED, N_TRAIN = 2, 5, 4

LAUNCHER = textwrap.dedent('''
    import hashlib, json, os, runpy, sys

    from sparseloc.perception import data, model

    seen, nets = [], []
    _getitem = data.BddPerceptionDataset.__getitem__
    _init = model.EvidentialMultiTaskNet.__init__

    def getitem(self, i):
        if self.augment:
            seen.append([self.epoch, self.set[self.indices[i]].name])
        return _getitem(self, i)

    def init(self, *args, **kwargs):
        _init(self, *args, **kwargs)
        nets.append(self)

    data.BddPerceptionDataset.__getitem__ = getitem
    model.EvidentialMultiTaskNet.__init__ = init

    sys.argv = ["sparseloc", *sys.argv[1:]]
    code = 0
    try:
        runpy.run_module("sparseloc", run_name="__main__", alter_sys=True)
    except SystemExit as e:
        code = e.code or 0
    h = hashlib.sha256()
    for name, t in sorted(nets[0].state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    with open(os.path.join(os.environ["DDP_TEST_OUT"], f"rank{os.environ['RANK']}.json"), "w") as f:
        json.dump({"seen": seen, "hash": h.hexdigest(), "world": os.environ["WORLD_SIZE"]}, f)
    sys.exit(code)
''')


def _preset(path: Path) -> Path:
    return write_tiny_preset(path, {"batch_size": 2, "val_batch_size": 2, "epochs": EPOCHS})


def _state_hash(state: dict) -> str:
    import hashlib

    h = hashlib.sha256()
    for name, t in sorted(state.items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("ddp")
    data_dir = make_set(base / "bdd", n_train=N_TRAIN, n_val=3)
    launcher = base / "launcher.py"
    launcher.write_text(LAUNCHER)
    run = base / "run"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "LOCAL_RANK", "WORLD_SIZE")}
    env.update(OMP_NUM_THREADS="1", DDP_TEST_OUT=str(base), CUDA_VISIBLE_DEVICES="")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(launcher), "train", "--data", str(data_dir), "--preset", str(_preset(base / "tiny.toml")),
           "--out", str(run), "--seed", str(SEED)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = [json.loads((base / f"rank{r}.json").read_text()) for r in range(2)]
    return {"run": run, "data": data_dir, "ranks": ranks, "stdout": proc.stdout}


def test_rank0_writes_one_checkpoint_and_one_row_per_epoch(ddp_run):
    run = ddp_run["run"]
    assert sorted(p.name for p in run.iterdir() if p.name != "tb") == ["checkpoint.pt", "metrics.csv"]
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["epoch"]) for r in rows] == list(range(1, EPOCHS + 1))
    assert [int(r["val_images"]) for r in rows] == [3] * EPOCHS
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    # batch size 2 per process, 4 images over 2 processes: one step per epoch
    assert ckpt["epoch"] == EPOCHS and ckpt["iteration"] == EPOCHS
    assert not any(k.startswith("module.") or k.startswith("net.") for k in ckpt["model"])
    if (run / "tb").is_dir():
        assert len(list((run / "tb").glob("events.out.tfevents.*"))) == 1
    # only rank 0 prints the summary
    assert ddp_run["stdout"].count("checkpoint in") == 1


def test_processes_see_disjoint_halves_of_the_single_process_shuffle(ddp_run):
    ranks = ddp_run["ranks"]
    assert [r["world"] for r in ranks] == ["2", "2"]
    names = sorted(p.stem for p in (ddp_run["data"] / "images" / "100k" / "train").iterdir())
    for epoch in range(EPOCHS):
        got = [[n for e, n in r["seen"] if e == epoch] for r in ranks]
        assert len(got[0]) == len(got[1]) == N_TRAIN // 2
        assert set(got[0]).isdisjoint(got[1])
        assert sorted(got[0] + got[1]) == names
        perm = torch.randperm(N_TRAIN, generator=torch.Generator().manual_seed(epoch_seed(SEED, epoch))).tolist()
        order = [names[i] for i in perm]
        assert got[0] == order[0::2] and got[1] == order[1::2]


def test_ranks_end_with_identical_weights_that_load_without_ddp(ddp_run):
    hashes = {r["hash"] for r in ddp_run["ranks"]}
    assert len(hashes) == 1
    ckpt = torch.load(ddp_run["run"] / "checkpoint.pt", weights_only=True)
    assert _state_hash(ckpt["model"]) in hashes
    p = Perception.from_checkpoint(ddp_run["run"] / "checkpoint.pt")
    assert p.epoch == EPOCHS


def test_distributed_validation_equals_single_process(ddp_run):
    """The merged per-process validation gives the numbers of one process on the saved weights."""
    p = Perception.from_checkpoint(ddp_run["run"] / "checkpoint.pt")
    # the epoch's validation ran before the recalibration fitted after the last epoch
    assert "recalibration" in torch.load(ddp_run["run"] / "checkpoint.pt", weights_only=True)
    p.model.recalibration = Recalibration()
    p.model.to(memory_format=torch.channels_last)  # as in CPU training
    ds = BddPerceptionDataset(ddp_run["data"], "val", p.input_hw)
    single = evaluate(p.model, DataLoader(ds, batch_size=2, collate_fn=collate), torch.device("cpu"))
    with open(ddp_run["run"] / "metrics.csv", newline="") as f:
        last = list(csv.DictReader(f))[-1]
    for k, v in single.items():
        got = float(last[k])
        if v != v:  # NaN
            assert got != got, k
        else:
            # the processes run other batches than one process would: equal up to the last bits
            assert got == pytest.approx(v, abs=1e-4), k


def test_distributed_env(monkeypatch):
    for k in ("RANK", "LOCAL_RANK", "WORLD_SIZE"):
        monkeypatch.delenv(k, raising=False)
    assert distributed_env() == (0, 0, 1)
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "4")
    assert distributed_env() == (3, 1, 4)


def test_python_m_sparseloc():
    proc = subprocess.run([sys.executable, "-m", "sparseloc", "train", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "torchrun --nproc_per_node" in proc.stdout
