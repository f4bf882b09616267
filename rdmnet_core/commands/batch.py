"""``rdmnet batch LOG_OR_FOLDER... --output DIR``: fleet replay, many logs in one command, locally or on Ray.

Each log gets the results folder ``rdmnet replay`` writes (same engine, same configuration: the replay options
below apply to every log), in ``DIR/NAME``; ``DIR/batch_summary.json`` / ``.md`` aggregate them. Runs in a local
process pool by default (``--workers``, default one per core, torch threads split between them), on a local Ray
with ``--ray`` or on an existing Ray cluster with ``--ray-address`` (needs ``pip install 'rdmnet_ros[fleet]'``).
A rerun skips the logs whose results folder is complete (``--force`` redoes them). Exit status: 0 when every log
is ok, 1 when any log failed (a timed-out one included), 4 when none failed but some lost data (skipped scans,
truncated / corrupt recording: `rdmnet replay`'s 4), 2 when the batch could not start (an --output that is,
contains or lies inside a recording is refused before any work), 130 when interrupted.
See :mod:`rdmnet_core.fleet`.
"""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import time
from pathlib import Path

from ..replay_run import add_config_arguments

LOG = logging.getLogger("rdmnet.batch")


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG_OR_FOLDER",
                   help="bags (.mcap/.db3/.bag, rosbag2 folders), KITTI folders, or folders to search for them")
    p.add_argument("--output", "-o", type=Path, required=True,
                   help="batch folder: one results folder per log + batch_summary.json/.md (reused on a rerun)")
    add_config_arguments(p)  # the replay options, applied to every log
    p.add_argument("--workers", type=int, help="logs processed at once (default: one per core; on a Ray cluster: "
                                               "as many as the cluster schedules)")
    p.add_argument("--threads", type=int,
                   help="torch / OpenMP threads per worker (default: cores // workers, at least 1; 1 on a cluster)")
    ray = p.add_mutually_exclusive_group()
    ray.add_argument("--ray", action="store_true", help="run the logs as tasks on a local Ray instance")
    ray.add_argument("--ray-address", metavar="ADDRESS",
                     help="run on an existing Ray cluster ('auto', 'ray://head:10001', 'head:6379')")
    p.add_argument("--force", action="store_true", help="redo logs whose results folder is already complete")
    p.add_argument("--log-timeout", type=float, default=0.0, metavar="SECONDS",
                   help="fail a log (reason 'timeout') that has not finished this many seconds after its worker "
                        "started it, and go on with the others: stops a log stuck on a stalled read (a hung "
                        "mount). Default 0 = no limit, because a log's run time grows with its length and the "
                        "registrar (a long drive with the network on CPU takes hours), so no fixed value is safe; "
                        "set a few times your longest log's replay time")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args) -> int:
    from .. import fleet
    from ..config_io import to_dict
    from ..replay_run import effective_config

    out: Path = args.output
    try:
        logs = fleet.discover_logs(args.logs)
    except fleet.FleetError as exc:
        LOG.error("%s", exc)
        return 2
    try:
        odom_cfg, reg_cfg = effective_config(args)
    except (ValueError, FileNotFoundError) as exc:
        LOG.error("configuration: %s", exc)
        return 2
    if args.workers is not None and args.workers < 1 or args.threads is not None and args.threads < 1:
        LOG.error("--workers and --threads must be at least 1")
        return 2
    if not args.log_timeout >= 0 or args.log_timeout == float("inf"):  # NaN fails the first test
        LOG.error("--log-timeout must be a finite number of seconds >= 0 (0: no limit), not %s", args.log_timeout)
        return 2
    try:
        fleet.check_output_apart(out, args.logs, logs)  # before anything is written or removed
    except fleet.FleetError as exc:
        LOG.error("%s", exc)
        return 2
    if args.ray or args.ray_address:
        try:
            fleet.import_ray()
        except fleet.FleetError as exc:
            LOG.error("%s", exc)
            return 2
    cluster = bool(args.ray_address)
    cores = _cores()
    workers = args.workers or (None if cluster else cores)
    threads = args.threads or (1 if cluster else max(1, cores // (workers or 1)))
    if workers and not cluster and workers * threads > cores:
        LOG.warning("%d workers x %d threads on %d cores: oversubscribed", workers, threads, cores)

    names = fleet.result_names(logs)
    out.mkdir(parents=True, exist_ok=True)
    previous = fleet.previous_rows(out)
    rows = {}
    specs = []
    for index, (path, name) in enumerate(zip(logs, names)):
        folder = out / name
        if not args.force and fleet.is_complete(folder):
            row = fleet.row_from_results(name, str(path), folder)
            before = previous.get(name, {})
            row.update({k: before.get(k) for k in ("wall_s", "cpu_s", "threads", "host", "attempts", "log_file")})
            row["resumed"] = True
            rows[index] = row
            continue
        specs.append({"index": index, "name": name, "path": str(path), "out_root": str(out),
                      "odom_cfg": odom_cfg, "reg_cfg": reg_cfg, "topic": args.topic, "gt_topic": args.gt_topic,
                      "max_scans": args.max_scans, "threads": threads})
    executor = (f"Ray cluster {args.ray_address}" if cluster else
                f"local Ray, {workers} workers x {threads} threads" if args.ray else
                f"local process pool, {min(workers, max(1, len(specs)))} workers x {threads} threads")
    LOG.info("%d logs (%d done before: skipped); %s; registrar %s%s", len(logs), len(rows), executor, reg_cfg.kind, " + GICP refinement" if reg_cfg.refines else "")

    config = {"odometry": to_dict(odom_cfg), "registrar": to_dict(reg_cfg),
              "replay": {"topic": args.topic, "gt_topic": args.gt_topic, "max_scans": args.max_scans},
              "workers": workers, "threads": threads}
    progress = fleet._Progress(enabled=not args.no_progress and bool(specs), total_logs=len(logs))
    if progress.bars:
        progress.bars[0].update(len(rows))

    def on_row(row) -> None:
        if row["status"] != "ok":
            progress.write(f"{row['name']}: {row['status']}: {row.get('error')}")

    t0 = time.perf_counter()
    interrupted = False
    try:
        if specs and (args.ray or cluster):
            rows.update(fleet.run_ray(specs, args.ray_address, None if cluster else workers * threads, threads,
                                      progress, on_row=on_row, log_timeout=args.log_timeout))
        elif specs:
            rows.update(fleet.run_local(specs, workers, progress, verbose=getattr(args, "verbose", False),
                                      on_row=on_row, log_timeout=args.log_timeout))
    except fleet.FleetError as exc:
        progress.close()
        LOG.error("%s", exc)
        return 2
    except KeyboardInterrupt:
        interrupted = True
        LOG.warning("interrupted: the logs finished so far are kept; rerun the same command to go on")
    finally:
        progress.close()
    wall = time.perf_counter() - t0
    for spec in specs:
        if spec["index"] not in rows:  # interrupted
            rows[spec["index"]] = {"name": spec["name"], "source": spec["path"], "status": "failed",
                                   "error": "interrupted before it finished", "interrupted": True}
        partial = out / fleet.WORK_DIR / "partial" / spec["name"]
        if partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    ordered = [rows[i] for i in sorted(rows)]
    table = fleet.build_table(ordered, wall, executor, config)
    fleet.write_table(out, table)
    sys.stdout.write(fleet.markdown_table(table))
    sys.stdout.flush()
    t = table["totals"]
    LOG.info("%d ok, %d with data lost, %d failed of %d logs; table in %s", t["ok"], t["data_lost"], t["failed"],
             t["logs"], out / fleet.SUMMARY_MD)
    if interrupted:
        return 130
    return 1 if t["failed"] else 4 if t["data_lost"] else 0


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser()
    add_arguments(p)
    sys.exit(main(p.parse_args()))
