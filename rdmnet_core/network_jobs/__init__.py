"""The network's share of the odometry engine's work, in the engine's process or in a process of its own.

* :mod:`.jobs`: the jobs themselves (:class:`NetworkJobs`: ``candidates``, ``edge``, ``recover``), pure functions
  of point arrays, and what they give back (:class:`Candidate`, :class:`EdgeCandidates`, :class:`Recovered`).
* :mod:`.prepared`: :class:`PreparedKeyframes`, the network's prepared keyframe clouds reused between edges.
* :mod:`.process`: the same jobs in a supervised child process (:class:`ProcessNetworkJobs`, restarted after a
  :class:`RestartBackoff` when it dies; jobs refused meanwhile with :class:`NetworkDown`).

Every name is re-exported here, so ``rdmnet_core.network_jobs.X`` keeps working.
"""
from .jobs import Candidate, EdgeCandidates, NetworkJobs, Recovered, RecoverySettings, full_resolution_candidate
from .prepared import KeyframeKey, PreparedKeyframes
from .process import NETWORK_DOWN, STATE_DOWN, STATE_STARTING, STATE_STOPPED, STATE_UP, NetworkDown, \
    ProcessNetworkJobs, RestartBackoff, lower_priority

__all__ = ["Candidate", "EdgeCandidates", "NETWORK_DOWN", "NetworkDown", "NetworkJobs", "ProcessNetworkJobs", "RecoverySettings",
           "PreparedKeyframes", "Recovered", "RestartBackoff", "full_resolution_candidate"]
