"""Training pipeline on a tiny simulated sequence: pairs, a falling loss, resume, checkpoints, 2-process gloo DDP."""
import copy
import os
import socket

import numpy as np
import pytest
import torch
import yaml

from rdmnet_core import config_io
from rdmnet_core.model.config import config_from_dict, load_rdmnet_config
from rdmnet_core.train.datasets import PairDataset, open_sequence
from rdmnet_core.train.trainer import TrainConfig, Trainer

# A very small RDMNet (same structure as rdmnet_small.yaml, narrower and shallower) so a step takes ~1 s here.
TINY_MODEL = {
    "backbone": {"init_voxel_size": 0.45, "group_norm": 4, "init_dim": 8, "output_dim": 32,
                 "neighbor_limits": [24, 24, 24, 24, 24]},
    "roformer": {"input_dim": 256, "hidden_dim": 16, "output_dim": 32, "num_heads": 4, "num_layers": 1,
                 "input_dim2": 32, "num_layers2": 1},
    "vote": {"mlps": [32, 32], "max_translate_range": [4.5, 4.5, 4.5], "nms_radius": 3.6},
    "coarse_matching": {"num_correspondences": 64},
    "fine_matching": {"num_points_in_patch": 32, "num_sinkhorn_iterations": 20},
}


def tiny_model_config():
    return config_from_dict({"model": copy.deepcopy(TINY_MODEL)})


def tiny_train_config(seq_dir, **over):
    cfg = config_io.from_dict(TrainConfig, {
        "data": {"train": [str(seq_dir)], "val": [str(seq_dir)], "point_limit": None, "num_workers": 0,
                 "voxel_size": 0.9},  # ~1-1.5k points per scan: a fast step; no random subsets (a fixed pair)
        "augment": {"enabled": False},
        "loss": {"positive_radius": 0.9, "n2n_radius": 1.8, "vote_mask_sq_distance": 5.4},
        "targets": {"num_targets": 128},  # all GT patch pairs: no draw noise in the loss curve
        "optim": {"lr": 3e-3},
        "seed": 3, "checkpoint_every": 0, "val_every": -1, "max_epochs": 100})
    for k, v in over.items():
        setattr(cfg, k, v)
    return cfg


@pytest.fixture(scope="module")
def sim_sequence(tmp_path_factory):
    """10 scans of a reduced HDL-64E (16 rings, 520 columns) along a straight street, 3 m apart: 2-3 pairs ~9 m."""
    from rdmnet_core.sim.sensors import get_sensor
    from rdmnet_core.sim.simulator import Simulator
    from rdmnet_core.sim.trajectory import make_trajectory
    from rdmnet_core.sim.writer import SequenceWriter

    out = tmp_path_factory.mktemp("sim") / "seq"
    traj = make_trajectory("straight", 40, seed=5, speed=10.0)
    indices = traj.subset(0, 10, 3)
    sim = Simulator(traj, get_sensor("hdl64").reduced(4, 4), seed=5)
    with SequenceWriter(out, bag=False) as w:
        for s in sim.run(indices):
            w.write(s)
    return out


def test_pairs_of_simulated_sequence(sim_sequence, tmp_path):
    seq = open_sequence(sim_sequence)
    ds = PairDataset([seq], tmp_path / "cache", voxel_size=0.45)
    assert len(ds) >= 2
    for rec in ds.records:
        d = np.linalg.norm(seq.poses[rec.ref_index, :3, 3] - seq.poses[rec.src_index, :3, 3])
        assert 7.0 <= d <= 10.0
    item = ds[0]
    # cached, voxelised scans; the GT maps src onto ref: most src points land within a voxel of a ref point
    assert len(list((tmp_path / "cache").rglob("*.npy"))) >= 2
    from scipy.spatial import cKDTree

    tree = cKDTree(item["ref_points"])

    def close_fraction(T):
        d, _ = tree.query(item["src_points"] @ T[:3, :3].T + T[:3, 3])
        return np.mean(d < 0.3)

    T = item["transform"].astype(np.float64)
    wrong = T.copy()
    wrong[:3, 3] += [0.0, 1.0, 0.0]
    assert close_fraction(T) > 2 * close_fraction(wrong)
    assert close_fraction(T) > 2 * close_fraction(np.linalg.inv(T))  # direction: src -> ref


def test_training_loss_falls_and_resume_is_exact(sim_sequence, tmp_path):
    mc = tiny_model_config()
    cfg = tiny_train_config(sim_sequence)
    cfg.data.cache_dir = str(tmp_path / "cache")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: one thread is faster (and steadier on a shared machine) than two
    try:
        _loss_and_resume(mc, cfg, sim_sequence, tmp_path)
    finally:
        torch.set_num_threads(threads)


def test_a_per_cloud_encoder_trains(sim_sequence, tmp_path):
    """backbone.norm_scope cloud (issue #32: a keyframe encoded once): the loss falls on the pair as with the
    official statistics, and the trained encoder's features of one cloud are the same alone and in the pair."""
    model = copy.deepcopy(TINY_MODEL)
    model["backbone"]["norm_scope"] = "cloud"
    cfg = tiny_train_config(sim_sequence)
    cfg.data.cache_dir = str(tmp_path / "cache")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trainer = Trainer(config_from_dict({"model": model}), cfg, tmp_path / "run", progress=False)
        trainer.datasets["train"].records = trainer.datasets["train"].records[:1]
        trainer.steps_per_epoch = 1
        trainer.fit(max_steps=6)
    finally:
        torch.set_num_threads(threads)
    losses = [h["loss"] for h in trainer.history]
    assert np.isfinite(losses).all() and np.mean(losses[-2:]) < 0.9 * np.mean(losses[:2]), losses
    from rdmnet_core.ops import build_cloud_pyramid, stack_pyramids

    item = trainer.datasets["train"][0]
    b = trainer.model.cfg.backbone
    ref, src = (build_cloud_pyramid(torch.from_numpy(np.ascontiguousarray(item[k], np.float32)), b.num_stages,
                                    b.init_voxel_size, b.init_radius, list(b.neighbor_limits))
                for k in ("ref_points", "src_points"))
    pair = stack_pyramids(ref, src)
    with torch.no_grad():
        trainer.model.eval()
        alone = trainer.model.encode(ref)[-1]
        together = trainer.model.encoder(torch.ones((pair.points[0].shape[0], 1)), pair, per_cloud=True)[-1]
    assert torch.allclose(together[:alone.shape[0]], alone, atol=1e-6)


def _loss_and_resume(mc, cfg, sim_sequence, tmp_path):
    full = Trainer(mc, cfg, tmp_path / "full", progress=False)
    full.datasets["train"].records = full.datasets["train"].records[:1]  # overfit one pair
    full.steps_per_epoch = 1
    full.fit(max_steps=4)
    at4 = {k: v.clone() for k, v in full.model.state_dict().items()}
    summary = full.fit(max_steps=8)  # fit continues where it stopped
    losses = [h["loss"] for h in full.history]
    assert summary["iteration"] == 8 and len(losses) == 8
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3]), losses
    for term in ("coarse", "gap", "vote", "node_on_pc", "n2p", "p2p", "n2n"):
        assert np.isfinite([h[term] for h in full.history]).all()

    # official checkpoint format, loadable as a model on its own (architecture stored with the weights)
    ckpt = torch.load(tmp_path / "full" / "checkpoints" / "last.pth", weights_only=True)
    assert {"epoch", "iteration", "model", "optimizer", "scheduler"} <= set(ckpt)
    from rdmnet_core.checkpoints import load_model

    model, cfg_loaded, meta = load_model(tmp_path / "full" / "checkpoints" / "last.pth")
    assert meta["iteration"] == 8 and cfg_loaded.model.backbone.init_dim == 8

    # interrupted after 2 steps, resumed to 4: same as the uninterrupted run at 4
    part = Trainer(mc, cfg, tmp_path / "part", progress=False)
    part.datasets["train"].records = part.datasets["train"].records[:1]
    part.steps_per_epoch = 1
    part.fit(max_steps=2)
    resumed = Trainer(mc, cfg, tmp_path / "part", progress=False)
    resumed.datasets["train"].records = resumed.datasets["train"].records[:1]
    resumed.steps_per_epoch = 1
    resumed.load_checkpoint(tmp_path / "part" / "checkpoints" / "last.pth")
    resumed.fit(max_steps=4)
    assert resumed.iteration == 4
    assert resumed.scheduler.get_last_lr() == pytest.approx([full.history[3]["lr"]])
    # Same losses step by step. Parameters: CPU float reductions are not bit-stable across runs and Adam turns
    # float noise of near-zero gradients into lr-sized moves, so compare against how far training moved them: a
    # resume bug (lost Adam moments, restarted LR schedule, replayed data) differs by the order of that distance.
    assert [h["loss"] for h in full.history[2:4]] == pytest.approx([h["loss"] for h in resumed.history], rel=1e-3)
    flat = lambda sd: torch.cat([v.reshape(-1).float() for v in sd.values()])  # noqa: E731
    init = flat(Trainer(mc, cfg, tmp_path / "init", progress=False).model.state_dict())
    a, b = flat(at4), flat(resumed.model.state_dict())
    assert torch.linalg.norm(a - b) < 0.02 * torch.linalg.norm(a - init)

    # validation metrics of the eval-mode network (values are whatever 8 steps give; the keys and ranges matter)
    res = full.validate()
    assert res["pairs"] == len(full.datasets["val"])
    assert 0.0 <= res["rr"] <= 1.0 and 0.0 <= res["ir"] <= 1.0 and 0.0 <= res["fmr"] <= 1.0
    # ... and the metric arithmetic against known answers: an oracle network that returns the ground truth moved
    # by 0.5 m along x (RR 1, RTE exactly 0.5 m, RRE 0) with fine correspondences of which 3 of 4 are exact (IR
    # 0.75, FMR 1); then 3 m off (RR 0, RRE / RTE NaN: means over no successful pair).
    from rdmnet_core.train.trainer import validate_model
    from rdmnet_core.train.forward import make_collate

    val = full.datasets["val"]
    gts = [make_collate(full.model.cfg.backbone)([val[i]]).transform.double() for i in range(len(val))]

    class Oracle(torch.nn.Module):
        def __init__(self, dx):
            super().__init__()
            self.cfg, self.k, self.dx = full.model.cfg, 0, dx

        def forward(self, pyramid, feats):
            T = gts[self.k].clone()
            self.k += 1
            T[0, 3] += self.dx
            src = torch.rand(40, 3, dtype=torch.float64) * 20
            ref = src @ gts[self.k - 1][:3, :3].T + gts[self.k - 1][:3, 3]
            ref[::4] += 2.0  # 10 of 40 correspondences off by 3.5 m
            return {"estimated_transform": T, "fine_ref_corr_points": ref, "fine_src_corr_points": src}

    good = validate_model(Oracle(0.5), val, "cpu")
    assert good["rr"] == 1.0 and good["rte_m"] == pytest.approx(0.5, abs=1e-9) and good["rre_deg"] < 1e-4
    assert good["ir"] == pytest.approx(0.75) and good["fmr"] == 1.0
    bad = validate_model(Oracle(3.0), val, "cpu")
    assert bad["rr"] == 0.0 and np.isnan(bad["rte_m"]) and bad["ir"] == pytest.approx(0.75)


def test_cli_train_and_resume(sim_sequence, tmp_path):
    from rdmnet_core.cli import main

    conf = {"model": copy.deepcopy(TINY_MODEL),
            "train": {"data": {"point_limit": 1000, "num_workers": 1, "voxel_size": 0.9}, "augment": {"yaw_only": True},
                      "targets": {"num_targets": 8}, "checkpoint_every": 1, "val_every": -1}}
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(conf))
    out = tmp_path / "run"
    base = ["train", "--config", str(path), "--output", str(out), "--train", str(sim_sequence), "--no-progress",
            "--threads", "1"]
    threads = torch.get_num_threads()
    try:
        _cli_runs(main, base, out, path, tmp_path, sim_sequence)
    finally:
        torch.set_num_threads(threads)  # --threads sets the process-wide torch setting


def _cli_runs(main, base, out, path, tmp_path, sim_sequence):
    assert main(base + ["--max-steps", "2"]) == 0
    assert torch.load(out / "checkpoints" / "last.pth", weights_only=True)["iteration"] == 2
    assert main(base + ["--resume", "--max-steps", "3"]) == 0
    assert torch.load(out / "checkpoints" / "last.pth", weights_only=True)["iteration"] == 3
    assert (out / "train.log").read_text().count("it 3 ") == 1
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 3
    assert main(["train", "--config", str(path), "--output", str(tmp_path / "none"), "--train",
                 str(tmp_path / "missing")]) == 2  # bad input: clear error, no traceback


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, seq_dir, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from rdmnet_core.train.ddp import init_distributed, shutdown_distributed

    ctx = init_distributed(torch.device("cpu"))
    cfg = tiny_train_config(seq_dir)
    cfg.data.cache_dir = os.path.join(out_dir, f"cache{rank}")
    trainer = Trainer(tiny_model_config(), cfg, out_dir, dist_ctx=ctx, progress=False)
    init = torch.cat([p.detach().reshape(-1).clone() for p in trainer.model.parameters()])
    indices = trainer._epoch_indices(0)
    trainer.fit(max_steps=2)
    final = torch.cat([p.detach().reshape(-1) for p in trainer.model.parameters()])
    torch.save({"init": init, "final": final, "indices": indices}, os.path.join(out_dir, f"rank{rank}.pt"))
    shutdown_distributed(ctx)


def test_ddp_two_cpu_processes_keep_identical_parameters(sim_sequence, tmp_path):
    import torch.multiprocessing as mp

    mp.spawn(_ddp_worker, args=(2, _free_port(), str(sim_sequence), str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    assert torch.equal(r0["init"], r1["init"])  # broadcast start
    assert not set(r0["indices"]) & set(r1["indices"])  # disjoint shards: each rank saw other pairs
    assert not torch.equal(r0["final"], r0["init"])  # it trained
    assert torch.equal(r0["final"], r1["final"])  # averaged gradients -> identical Adam steps
    assert (tmp_path / "checkpoints" / "last.pth").is_file()  # written by rank 0


def test_icp_refine_measured_refines_only_sequences_with_measured_ground_truth(sim_sequence, tmp_path):
    """``icp_refine="measured"``: a simulated sequence (simulation.yaml beside its scans: exact GT) keeps its ground
    truth bit for bit; the same scans without that file count as measured and get the ICP-refined one (cached)."""
    import shutil

    measured = tmp_path / "measured"
    shutil.copytree(sim_sequence, measured)
    (measured / "simulation.yaml").unlink()
    sim, real = open_sequence(sim_sequence), open_sequence(measured)
    assert sim.simulated and not real.simulated
    plain = PairDataset([sim, real], tmp_path / "cache", voxel_size=0.3)
    ds = PairDataset([sim, real], tmp_path / "cache", voxel_size=0.3, icp_refine="measured")
    assert len(ds) == len(plain) > 0
    for a, b in zip(plain.records, ds.records):
        if a.sequence == sim.name:
            np.testing.assert_array_equal(a.transform, b.transform)
        else:  # ICP on exact simulated geometry moves the truth by no more than its own noise (a few cm)
            assert not np.array_equal(a.transform, b.transform)
            assert np.linalg.norm(a.transform[:3, 3] - b.transform[:3, 3]) < 0.05
    n_real = sum(r.sequence == real.name for r in ds.records)
    assert len(list((tmp_path / "cache").rglob("icp_*.json"))) == n_real
    with pytest.raises(ValueError, match="icp_refine"):
        PairDataset([sim], tmp_path / "cache", voxel_size=0.3, icp_refine="sometimes")


def test_icp_refinement_of_ground_truth(sim_sequence, tmp_path):
    """The optional ICP refinement pulls a perturbed GT back to the exact simulated transform, and is cached."""
    from rdmnet_core.geometry import relative_errors
    from rdmnet_core.pair_metrics import icp_refined_ground_truth

    seq = open_sequence(sim_sequence)
    ds = PairDataset([seq], tmp_path / "cache", voxel_size=0.3)
    rec = ds.records[0]
    ref, src = ds.cache.load(seq, rec.ref_index), ds.cache.load(seq, rec.src_index)
    bad = rec.transform.copy()
    bad[:3, 3] += [0.15, -0.1, 0.05]
    refined = icp_refined_ground_truth(ref, src, bad)
    e_bad = relative_errors(bad, rec.transform)[1]
    e_ref = relative_errors(refined, rec.transform)[1]
    assert e_ref < 0.5 * e_bad, (e_bad, e_ref)
    refined_ds = PairDataset([seq], tmp_path / "cache", voxel_size=0.3, icp_refine=True)
    assert len(list((tmp_path / "cache").rglob("icp_*.json"))) == len(refined_ds)
    assert relative_errors(refined_ds.records[0].transform, rec.transform)[1] < 0.1
