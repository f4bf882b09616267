#!/usr/bin/env python3
"""CPU budget of the live node: what one second of sensor data costs the engine, part by part, in CPU seconds.

The node must spend less CPU per second of data than the machine has cores, or it drops scans / skips keyframe
edges. This replays a sequence through the node's engine configuration in line (``edge_mode: sync``, so every
part runs in this process and is timed on its own) and reports the median CPU time of:

  tracking      ``OdometryEngine.process`` of a scan that is not a keyframe (preprocessing, deskewing, GICP);
  keyframe      the extra cost of a scan that becomes a keyframe, without the network (full-resolution edge);
  network edge  one keyframe edge by the network (its registration, GICP from its answer, the fit of both),
                on ``--threads`` torch threads;

and, from the sequence's own rate and keyframe spacing, the CPU seconds per second of data (``cores_needed``).
The player, DDS and the message conversions come on top (not counted here).

    python tools/bench_cpu_budget.py SEQUENCE [--scans 120] [--threads 1] [--json out.json]

SEQUENCE: e.g. the folder of ``rdmnet simulate --output sim --scans 300 --motion-distortion`` (10 Hz HDL-64E).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, List

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence")
    ap.add_argument("--scans", type=int, default=120, help="scans of SEQUENCE to run (default 120)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the network (default 1)")
    ap.add_argument("--json", default="")
    ap.add_argument("--no-prepared", action="store_true",
                    help="prepare both clouds of every network edge anew (no prepared-keyframe cache; same poses)")
    ap.add_argument("--checkpoint", default="", help="the network's model file (default: the shipped one)")
    a = ap.parse_args()

    import torch

    from rdmnet_core.odometry import OdometryEngine
    from rdmnet_core.provenance import provenance, with_provenance
    from rdmnet_core.registration import make_registrar, make_tracker
    from rdmnet_core.settings import NodeSettings
    from rdmnet_core.sources import open_source

    from rdmnet_core.threads import limit_blas_threads

    torch.set_num_threads(a.threads)
    settings = NodeSettings()
    if a.checkpoint:
        settings = dataclasses.replace(settings, registrar=dataclasses.replace(settings.registrar,
                                                                               checkpoint=a.checkpoint))
    limit_blas_threads(settings.blas_threads)  # as the node does (its default: 1)
    odom = dataclasses.replace(settings.odometry, edge_mode="sync")  # the node's engine, every part in line
    engine = OdometryEngine(odom, make_registrar(settings.registrar), tracker=make_tracker(settings.registrar),
                            prepared_keyframes=0 if a.no_prepared else 2)

    network_s: List[float] = []
    jobs = engine._jobs
    edge = jobs.edge  # the whole edge job: the newer keyframe's prepare (kept for the next edge) included

    def timed_edge(*args, **kwargs):
        c0 = time.process_time()
        try:
            return edge(*args, **kwargs)
        finally:
            network_s.append(time.process_time() - c0)

    jobs.edge = timed_edge
    scans = []
    for scan in open_source(a.sequence):
        scans.append(scan)
        if len(scans) >= a.scans:
            break
    tracking: List[float] = []
    keyframe: List[float] = []
    for i, scan in enumerate(scans):
        before, kf_before = len(network_s), engine.stats["keyframes"]
        c0 = time.process_time()
        engine.process(scan)
        cpu = time.process_time() - c0 - sum(network_s[before:])
        if i == 0:
            continue  # the first scan only becomes the first keyframe
        (keyframe if engine.stats["keyframes"] > kf_before else tracking).append(cpu)
    span_s = (scans[-1].stamp_ns - scans[0].stamp_ns) * 1e-9
    rate = (len(scans) - 1) / span_s
    kf_rate = (len(keyframe)) / span_s
    med = {"tracking_s": float(np.median(tracking)), "keyframe_extra_s": float(np.median(keyframe)),
           "network_edge_s": float(np.median(network_s)) if network_s else None}
    parts: Dict[str, float] = {"tracking": rate * med["tracking_s"],
                               "keyframe": kf_rate * med["keyframe_extra_s"],
                               "network": kf_rate * (med["network_edge_s"] or 0.0)}
    result = {"sequence": str(a.sequence), "scans": len(scans), "scan_rate_hz": rate, "keyframes": len(keyframe),
              "keyframe_rate_hz": kf_rate, "network_edges": len(network_s), "torch_threads": a.threads,
              "prepared_reused": engine.stats["edges"]["prepared_reused"],
              "median_cpu": med, "cpu_s_per_data_s": parts, "cores_needed": sum(parts.values()),
              "cores_needed_without_network": parts["tracking"] + parts["keyframe"]}
    print(f"{len(scans)} scans at {rate:.1f} Hz, {len(keyframe)} keyframes ({kf_rate:.2f} per s), "
          f"{len(network_s)} network edges")
    print(f"median CPU: tracking {1e3 * med['tracking_s']:.0f} ms/scan, keyframe +{1e3 * med['keyframe_extra_s']:.0f} ms, "
          f"network edge {med['network_edge_s'] or float('nan'):.2f} s ({a.threads} thread(s))")
    print("CPU s per s of data: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()) +
          f" -> {result['cores_needed']:.2f} cores ({result['cores_needed_without_network']:.2f} without the network)")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(with_provenance(result, provenance(threads=a.threads)), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
