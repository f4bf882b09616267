"""Names the engine writes out: why a scan was skipped or degraded, where a pose came from, the modes of a setting.

Stable strings: they appear in logs, summary.json, registrations.csv and /diagnostics. Each is a ``StrEnum`` member,
equal to (and formatted as) its value, so files and topics carry exactly the strings they always did.
"""
from __future__ import annotations

from enum import StrEnum


class SkipReason(StrEnum):
    """Why a scan produced no estimate (ProcessResult.skipped_reason; stats["skipped"])."""

    EMPTY = "empty_cloud"
    NON_FINITE = "all_points_non_finite"
    TOO_FEW = "too_few_points"
    STAMP = "stamp_not_increasing"
    OUT_OF_BOUNDS = "too_few_points_within_max_abs_coordinate"


class DegradedReason(StrEnum):
    """What lost the tracking (OdometryEstimate.degraded_reason; stats["degraded_reasons"])."""

    FAILED = "registration_failed"
    ERROR = "registrar_error"
    INLIERS = "too_few_inliers"
    CONFIDENCE = "low_confidence"
    PRIOR = "implausible_motion_vs_prior"
    SPEED = "implausible_speed"
    FIT = "poor_fit"
    GAP = "gap_in_data"
    STAMP_JUMP = "stamp_jump_back"
    NO_PRIOR = "no_motion_prior"  # no velocity yet (second scan, after a reset): the network registers prior-free


class PoseSource(StrEnum):
    """Where a pose came from (OdometryEstimate.pose_source; counted in stats["pose_sources"])."""

    INIT = "init"
    TRACKING = "tracking"  # GICP against the current keyframe, seeded by the motion prior
    EDGE = "network_edge"  # a keyframe whose edge the network won in arbitration
    RECOVERY = "recovery"  # re-localised against a buffered keyframe without the prior
    PRIOR = "prior"  # degraded: the bounded motion prior
    REANCHOR = "reanchor"  # degraded, and the keyframe re-anchored on the prior (the last resort)
    NETWORK = "network"  # network_every_scan: the network registered the scan (the v1 engine)


# The module-level names of the single-module engine, kept: tests, tools and the node import them.
SKIP_EMPTY, SKIP_NON_FINITE, SKIP_TOO_FEW = SkipReason.EMPTY, SkipReason.NON_FINITE, SkipReason.TOO_FEW
SKIP_STAMP, SKIP_OUT_OF_BOUNDS = SkipReason.STAMP, SkipReason.OUT_OF_BOUNDS
DEG_FAILED, DEG_ERROR, DEG_INLIERS = DegradedReason.FAILED, DegradedReason.ERROR, DegradedReason.INLIERS
DEG_CONFIDENCE, DEG_PRIOR, DEG_SPEED = DegradedReason.CONFIDENCE, DegradedReason.PRIOR, DegradedReason.SPEED
DEG_FIT, DEG_GAP, DEG_STAMP_JUMP = DegradedReason.FIT, DegradedReason.GAP, DegradedReason.STAMP_JUMP
DEG_NO_PRIOR = DegradedReason.NO_PRIOR
SRC_INIT, SRC_TRACKING, SRC_EDGE = PoseSource.INIT, PoseSource.TRACKING, PoseSource.EDGE
SRC_RECOVERY, SRC_PRIOR, SRC_REANCHOR, SRC_NETWORK = (PoseSource.RECOVERY, PoseSource.PRIOR, PoseSource.REANCHOR,
                                                      PoseSource.NETWORK)
POSE_SOURCES = tuple(PoseSource)

EDGE_MODES = ("sync", "async", "process")
PRIOR_MODES = ("auto", "pretransform", "none")
TRACKERS = ("keyframe", "local_map")  # OdometryConfig.tracker
