"""Tables of the README and docs/*.md generated from the raw results committed under ``docs/results/``.

A generated table sits between two markers in the Markdown::

    <!-- report:engine_v2_compare -->
    ... (rewritten by ``rdmnet report``; do not edit by hand) ...
    <!-- /report -->

:func:`regenerate` rewrites only those blocks (keeping the opening marker's indentation, so a table can sit in a
list item); everything else in the file is left as written. ``rdmnet report --check`` fails when a committed block
differs from what the committed JSON gives, so a changed figure is a changed result file in the diff.

The repository is the checkout given (``--repo``) or the one holding the current directory, never the folder
this package is installed in: an installed package has no README, and a second checkout must check its own.

Modules: :mod:`.core` (markers, checkout, result files, shared cells), :mod:`.engine_tables` (odometry, gaps,
hard suite), :mod:`.deskew_tables`, :mod:`.model_tables` (the network alone), :mod:`.runtime_tables` (node,
CPU budget, scaling, fleet) and :mod:`.rewrite` (the block names, rewriting and checking the files). Every
name is re-exported here, so ``rdmnet_core.report.X`` keeps working.
"""
from .core import BLOCK_RE, DOCS_DIR, LOST_PERCENT, METHOD_TITLES, README, RESULTS, ReportError, ate, doc_files, \
    drift_cell, find_repo, load, source_line
from .deskew_tables import DESKEW_LOST_PERCENT, DESKEW_ORACLES, DESKEW_RUNS, DESKEW_SENSORS, deskew_table, \
    render_deskew, render_deskew_cost, render_deskew_default, render_deskew_smooth
from .engine_tables import ENGINE_V2_LABELS, HEADLINE_LABELS, HEADLINE_METHODS, KIND_TITLES, gap_table, hard_table, \
    odometry_table, render_engine_v2_compare, render_engine_v2_gaps, render_engine_v3_compare, render_hard_suite, \
    render_headline
from .model_tables import NETWORK_STAGES, render_calibration, render_model_targets, render_network_latency, \
    render_pairs_same_set, render_training_validation
from .rewrite import RENDERERS, regenerate, render, run_report
from .runtime_tables import FLEET_LOG_S, FLEET_LOGS_PER_DAY, FLEET_RATE_HZ, FLEET_TASKS, fleet_costs, \
    render_cpu_budget, render_fleet_on_paper, render_fleet_throughput, render_node_realtime, render_scaling_points, \
    render_scaling_superpoints

__all__ = ["BLOCK_RE", "RENDERERS", "ReportError", "doc_files", "find_repo", "regenerate", "render", "run_report"]
