"""Global registration on real KITTI seq 00 pairs around the two turns: KISS-Matcher against the network from yaw
hypotheses over the whole circle, each verified (rdmnet_core.recovery), with CPU seconds per pair.

    .venv/bin/python tools/bench_global_registration.py [--pairs 36:46,71:80,...] [--yaw-step 60] [--threads 1]
                                                        [--no-network]

Pairs ``i:j`` are key-frame indices of ../shared/data/kitti00_keyframes_000-099 (src j onto ref i; ground truth
from the official poses). The scans are raw (not deskewed): inside the first turn GICP's own optimum lies
1.3-1.8 deg from the ground truth, so every row also gives ``floor``, the error of GICP started from the truth,
and an answer counts as right (``ok``) when it is accepted and within 0.2 m / 0.5 deg of that optimum (the same
basin, whatever the distortion). Then ``--wrong`` pairs without overlap: every acceptance there is wrong. CPU seconds are those of this process (time.process_time, every thread).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RDMNET_SHARED", REPO.parent / "shared"))
# 12 pairs: relative yaw 40-90 deg, 4-15 m apart, both turns of the 174 m stretch
DEFAULT_PAIRS = "36:46,35:44,38:44,34:43,40:44,38:42,71:80,70:79,72:78,74:80,76:80,72:81"
# seq 00 key frames 60-130 m apart, and seq 09 against seq 00
DEFAULT_WRONG = "10:80,0:99,20:60,09:71"


def _yaw_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default=DEFAULT_PAIRS)
    ap.add_argument("--yaw-step", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the shared 2-core CI machine: 1)")
    ap.add_argument("--no-network", action="store_true")
    ap.add_argument("--wrong", default=DEFAULT_WRONG, help="pairs without overlap (every acceptance is wrong); "
                    "'09:i' = KITTI seq 09 frame 10 onto seq 00 key frame i")
    a = ap.parse_args()

    import torch

    torch.set_num_threads(a.threads)
    from rdmnet_core.geometry import relative_errors
    from rdmnet_core.recovery import GlobalRegistration, GlobalRegistrationConfig
    from rdmnet_core.registration import GicpRegistrar, RegistrarConfig, make_registrar
    from rdmnet_core.sources.kitti import KittiSource

    pairs = [tuple(int(x) for x in p.split(":")) for p in a.pairs.split(",")]
    tmp = tempfile.TemporaryDirectory()
    folder = SHARED / "data/kitti00_keyframes_000-099"
    subprocess.run([sys.executable, str(folder / "expand.py"), tmp.name], check=True, capture_output=True)
    source = KittiSource(tmp.name)

    def load(i: int) -> np.ndarray:
        return np.fromfile(source.files[i], np.float32).reshape(-1, 4)[:, :3]

    kiss = GlobalRegistration(GlobalRegistrationConfig(methods=("kiss_matcher",)))
    methods = {"kiss_matcher": kiss}
    if not a.no_network:
        network = make_registrar(RegistrarConfig(device="cpu"))
        methods["network"] = GlobalRegistration(
            GlobalRegistrationConfig(methods=("network",), network_yaw_step_deg=a.yaw_step), network)
    floor_gicp = GicpRegistrar(kiss.config.verification.gicp)

    print(f"{'pair':>7} {'yaw':>6} {'dist':>5} {'floor':>12} | " +
          " | ".join(f"{m:^40}" for m in methods))
    print(f"{'':>7} {'deg':>6} {'m':>5} {'m / deg':>12} | " +
          " | ".join(f"{'acc':>3} {'ok':>3} {'err m / deg':>13} {'yaw h':>5} {'CPU s':>6} {'fit':>5}" for _ in methods))
    rows = {m: [] for m in methods}
    for i, j in pairs:
        src, ref = load(j), load(i)
        T_gt = source.ground_truth.relative(i, j)
        # GICP's optimum near the truth, on the same 0.3 m voxels as the verification
        s3, r3 = kiss._downsample(src.astype(np.float64)), kiss._downsample(ref.astype(np.float64))
        T_floor = floor_gicp.register(s3, r3, initial_guess=T_gt).transform
        fr, ft = relative_errors(T_floor, T_gt)
        line = f"{i:>3}:{j:<3} {_yaw_deg(T_gt):>6.1f} {np.linalg.norm(T_gt[:3, 3]):>5.1f} {ft:>5.2f} / {fr:>4.2f} | "
        cells = []
        for m, g in methods.items():
            res = g.register(src, ref)
            er, et = relative_errors(res.T, T_gt)
            dr, dt = relative_errors(res.T, T_floor)
            ok = res.valid and dt <= 0.2 and dr <= 0.5
            kept = [at for at in res.attempts if not at.reason]  # the accepted answers; the best fit is kept
            hyp = max(kept, key=lambda at: at.verdict.fit).yaw_deg if kept else None
            rows[m].append((res.valid, ok, res.cost_s))
            err = f"{et:5.2f} / {er:5.2f}" if res.valid else f"{res.reason[:13]:>13}"
            cells.append(f"{'yes' if res.valid else 'no':>3} {'yes' if ok else 'no':>3} {err:>13} "
                         f"{'' if hyp is None else f'{hyp:g}':>5} {res.cost_s:>6.2f} {res.fit:>5.2f}")
        print(line + " | ".join(cells), flush=True)
    wrong = {m: 0 for m in methods}
    pairs_wrong = [p.split(":") for p in a.wrong.split(",") if p]
    for i, j in pairs_wrong:
        ref = load(int(j))
        src = (np.fromfile(SHARED / "data/kitti_09_frames_0010-0014/velodyne/000010.bin", np.float32)
               .reshape(-1, 4)[:, :3] if i == "09" else load(int(i)))
        cells = []
        for m, g in methods.items():
            res = g.register(src, ref)
            wrong[m] += int(res.valid)
            cells.append(f"{m} {'ACCEPTED' if res.valid else 'refused'} ({res.reason or res.method}, "
                         f"{len(res.attempts)} answer(s), CPU {res.cost_s:.2f} s)")
        print(f"no overlap {i}:{j}: " + "; ".join(cells), flush=True)
    print()
    for m in methods:
        print(f"{m:>12}: pairs without overlap accepted (wrongly) {wrong[m]}/{len(pairs_wrong)}")
    for m, r in rows.items():
        acc = sum(v for v, _, _ in r)
        ok = sum(o for _, o, _ in r)
        cost = np.array([c for _, _, c in r])
        print(f"{m:>12}: accepted {acc}/{len(r)}, right {ok}/{len(r)}, accepted but wrong {acc - ok}; "
              f"CPU s per pair median {np.median(cost):.2f}, max {cost.max():.2f}")
    if "network" in rows:
        both = [(k[1], n[1]) for k, n in zip(rows["kiss_matcher"], rows["network"])]
        print(f"right by both {sum(k and n for k, n in both)}, KISS-Matcher only {sum(k and not n for k, n in both)}, "
              f"network only {sum(n and not k for k, n in both)}, neither {sum(not k and not n for k, n in both)}")


if __name__ == "__main__":
    main()
