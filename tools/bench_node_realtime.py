#!/usr/bin/env python3
"""The live node at sensor rate: a bag played at rate 1.0 (not lockstep) into ``rdmnet_node`` over DDS.

Measures, from one observer process that sees both topics: the share of input clouds answered by an odometry
message, the latency from a cloud's arrival to its odometry's arrival (p50 / p95 / max, wall clock), and the
node's final /diagnostics (dropped scans, keyframe-edge arbitration, worker backlog).

    python tools/bench_node_realtime.py BAG [--topic /points] [--registrar rdmnet] [-p NAME:=VALUE] [--json out.json]

BAG: e.g. ``rdmnet simulate --output sim --scans 300 --motion-distortion`` (its mcap bag, 10 Hz HDL-64E).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _portable(argv):
    """The command as it reruns from a checkout (repository-relative, ``$RDMNET_SHARED/...``)."""
    sys.path.insert(0, str(REPO))
    from rdmnet_core.provenance import portable_command

    return portable_command(argv)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag")
    ap.add_argument("--topic", default="/points")
    ap.add_argument("--registrar", default="rdmnet")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--domain", type=int, default=77)
    ap.add_argument("--json", default="")
    ap.add_argument("--param", "-p", action="append", default=[], metavar="NAME:=VALUE",
                    help="extra node parameter, e.g. odometry.edge_mode:=process (repeatable)")
    a = ap.parse_args()

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2

    env = dict(os.environ, ROS_DOMAIN_ID=str(a.domain), PYTHONUNBUFFERED="1")
    node = subprocess.Popen([sys.executable, "-m", "rdmnet_ros.node", "--ros-args", "--params-file",
                             str(REPO / "config" / "rdmnet_ros.yaml"), "-p", f"registrar.kind:={a.registrar}",
                             "-p", f"input_topic:={a.topic}", *[x for p in a.param for x in ("-p", p)]], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=a.domain)
    obs = rclpy.create_node("rdmnet_rt_observer", context=ctx)
    lock = threading.Lock()
    clouds, odoms, diags = {}, {}, []

    def stamp(msg):
        return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec

    def on_cloud(msg):
        with lock:
            clouds.setdefault(stamp(msg), time.monotonic())

    def on_odom(msg):
        with lock:
            odoms.setdefault(stamp(msg), time.monotonic())

    def on_diag(msg):
        with lock:
            diags.append({kv.key: kv.value for s in msg.status for kv in s.values})

    obs.create_subscription(PointCloud2, a.topic, on_cloud, qos_profile_sensor_data)
    obs.create_subscription(Odometry, "/rdmnet/odometry", on_odom, 50)
    obs.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(obs)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    try:
        t0 = time.monotonic()
        while not diags and time.monotonic() - t0 < 120:  # the node is up once it reports
            time.sleep(0.2)
        play = subprocess.run([sys.executable, "-m", "rdmnet_core.cli", "play", a.bag, "--rate", str(a.rate),
                               "--publish-topic", a.topic, "--no-progress"], env=env, capture_output=True, text=True)
        time.sleep(5.0)  # the last answers and edges
    finally:
        node.send_signal(2)
        try:
            node.wait(15)
        except subprocess.TimeoutExpired:
            node.kill()
        ex.shutdown()
        rclpy.shutdown(context=ctx)
    with lock:
        lat = np.array([odoms[s] - clouds[s] for s in clouds if s in odoms]) * 1e3
        out = {"command": _portable(sys.argv), "play_rc": play.returncode, "clouds_seen": len(clouds),
               "answered": int(sum(s in odoms for s in clouds)),
               "answered_pct": 100.0 * sum(s in odoms for s in clouds) / max(1, len(clouds)),
               "latency_ms": {"p50": float(np.percentile(lat, 50)) if len(lat) else None,
                              "p95": float(np.percentile(lat, 95)) if len(lat) else None,
                              "max": float(lat.max()) if len(lat) else None},
               "diagnostics": diags[-1] if diags else {}}
    sys.path.insert(0, str(REPO))
    from rdmnet_core.provenance import provenance

    out = {"provenance": provenance(), **out}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
