"""Fleet replay: many logs through the replay engine, in a local process pool or as Ray tasks.

Every log runs :func:`rdmnet_core.replay_run.run_replay`, the call behind ``rdmnet replay``, with one shared
configuration, so a log's results folder is the same whether ``replay``, a local ``batch`` worker or a Ray task
wrote it. Layout of the batch output folder::

    DIR/NAME/                 one results folder per log, exactly as `rdmnet replay` writes it
    DIR/batch_summary.json    the aggregated table (one row per log, totals, throughput)
    DIR/batch_summary.md      the same as a Markdown table
    DIR/_batch/logs/NAME.log  each log's replay log
    DIR/_batch/partial/NAME/  a log in progress (moved to DIR/NAME when complete, so DIR/NAME is never half written)

Failures stay with their log: a log that cannot be opened or raises (``failed``), or whose recording ends early
or has undecodable scans (``data_lost``, as `rdmnet replay`'s exit status 4) gets its row with the error, and the
batch goes on. A worker process that dies is replaced and its log retried
once (Ray: ``max_retries=1``). A rerun skips every log whose results folder is complete (``force`` redoes them).

Safety: the batch folder must lie apart from the recordings (:func:`check_output_apart`); DIR/NAME is replaced
only when it holds nothing but an earlier replay's results (:func:`is_replay_results`), else that log fails;
a log named like the batch's own entries (``_batch``) gets its parent folder's name prepended. A log running
past ``log_timeout`` fails with reason ``timeout`` and the others go on.

Modules, one concept each: :mod:`.logs` (finding the logs, naming their results folders, the safety checks of the
batch folder), :mod:`.worker` (one log: replay it, its table row), :mod:`.local` (the local process pool),
:mod:`.ray_tasks` (Ray), :mod:`.progress` (the progress bars) and :mod:`.table` (the summary table). Everything
``rdmnet batch`` and the tests use is importable from here.
"""
from __future__ import annotations

from .local import run_local
from .logs import (LOG_SUFFIXES, RESERVED_NAMES, SUMMARY_JSON, SUMMARY_MD, WORK_DIR, FleetError,
                   check_output_apart, discover_logs, is_complete, is_replay_results, result_names)
from .progress import _Progress  # noqa: F401 - rdmnet batch makes the bars (fleet._Progress)
from .ray_tasks import check_results_present, import_ray, run_ray
from .table import build_table, markdown_table, previous_rows, write_table
from .worker import FAULT_ENV, TIMEOUT, log_status, process_log, row_from_results

__all__ = ["discover_logs", "result_names", "is_complete", "process_log", "run_local", "run_ray", "build_table",
           "write_table", "markdown_table", "log_status", "row_from_results", "previous_rows", "FleetError",
           "import_ray", "check_output_apart", "check_results_present", "is_replay_results", "RESERVED_NAMES",
           "TIMEOUT", "FAULT_ENV", "LOG_SUFFIXES", "SUMMARY_JSON", "SUMMARY_MD", "WORK_DIR"]
