"""A 2-process gloo DistributedDataParallel step on CPU: gradients are all-reduced."""

import socket

import pytest
import torch
import torch.multiprocessing as mp

from ddp_worker import one_step, worker

pytest.importorskip("nuscenes")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_gloo_step(tmp_path):
    from attbev_warp.data.synthetic import build_synthetic_nuscenes

    root = build_synthetic_nuscenes(tmp_path / "nusc")
    out = tmp_path / "ddp"
    out.mkdir()
    mp.spawn(worker, args=(2, free_port(), str(root), str(out)), nprocs=2)
    rank0, rank1 = torch.load(out / "rank0.pt"), torch.load(out / "rank1.pt")
    assert all(torch.equal(rank0[k], rank1[k]) for k in rank0)  # identical after the step: gradients were averaged
    assert (out / "last.pth").exists()  # rank 0 wrote the checkpoint
    alone = one_step(str(root), str(tmp_path / "alone"))  # one process: sample 0 only
    assert any(not torch.equal(alone[k], rank0[k]) for k in alone)  # the DDP step also used rank 1's sample


def test_two_process_eval_matches_one_process(tmp_path):
    import json

    from attbev_warp import cli
    from attbev_warp.data.synthetic import build_synthetic_nuscenes

    from ddp_worker import eval_worker

    root = str(build_synthetic_nuscenes(tmp_path / "nusc"))
    mp.spawn(eval_worker, args=(2, free_port(), root, str(tmp_path / "two")), nprocs=2)
    assert cli.main(["eval", "--dataroot", root, "--preset", "attbev-tiny", "--sweeps", "0", "--out", str(tmp_path / "one")]) == 0
    two, one = (json.loads((tmp_path / d / "results_nusc.json").read_text()) for d in ("two", "one"))
    assert two["results"].keys() == one["results"].keys() and len(one["results"]) == 12  # every sample, once
    assert two == one  # the same detections, gathered from both ranks
    metrics = [json.loads((tmp_path / d / "report.json").read_text()) for d in ("two", "one")]
    assert metrics[0] == metrics[1]
