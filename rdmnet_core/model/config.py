"""Typed configuration of the RDMNet network and of its inference (the ``Registrar``).

The field names follow the official ``experiments/config.py`` of RDMNet where one exists (``init_dim``,
``base_radius``, ``num_points_in_patch``, ...), so a value can be compared with the reference by name. Every
width / depth variant of the architecture (the official KITTI model, the reduced golden model, the small shipped
default) is just another YAML file under ``config/``.

A YAML file has two sections, ``model`` (everything that shapes the network and its matching / estimation steps) and
``inference`` (how the ``Registrar`` prepares inputs and post-processes the result). Unknown keys are errors.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

from .. import config_io

# Top-level YAML sections this module reads; other sections of the same file are owned by other parts of the
# project (``train`` for the training loop) and are ignored here, any other name is a typo and an error.
_OTHER_SECTIONS = ("train", "description")


@dataclass
class BackboneConfig:
    """KPConv-FPN encoder/decoder and the multi-scale neighbourhood pyramid."""

    num_stages: int = 5
    init_voxel_size: float = 0.3  # m; stage-1 points are the (already voxelized) input, stage i>1 voxel = v*2^(i-1)
    kernel_size: int = 15  # KPConv kernel points
    base_radius: float = 4.25  # conv radius of stage 1 = base_radius * init_voxel_size
    base_sigma: float = 2.0  # KPConv influence extent of stage 1 = base_sigma * init_voxel_size
    group_norm: int = 32  # GroupNorm groups (not stored in a state dict: a config value, see checkpoints.py)
    input_dim: int = 1  # input feature: constant 1 per point
    init_dim: int = 64
    output_dim: int = 256  # fine (stage-2) feature width; the decoder adds one p2p overlap-logit channel
    # KPConv neighbour caps per stage. The official code calibrates them on its training set; these are the values
    # its calibration gives on the KITTI demo scans (golden config_reduced.json) and the ones the golden data uses.
    neighbor_limits: Tuple[int, ...] = (65, 62, 68, 70, 80)
    # GroupNorm statistics of the encoder: "pair" (the official: over both stacked clouds) or "cloud" (per cloud, so
    # that a cloud's encoding does not depend on its partner and an odometry keyframe is encoded once for its two
    # edges; Registrar.prepare then encodes the cloud). The decoder, after the cross-attention, is the same in both.
    norm_scope: str = "pair"

    @property
    def init_radius(self) -> float:
        return self.base_radius * self.init_voxel_size

    @property
    def init_sigma(self) -> float:
        return self.base_sigma * self.init_voxel_size

    def voxel_size(self, stage: int) -> float:
        """Grid size of stage ``stage`` (0-based: stage 0 = input points)."""
        return self.init_voxel_size * 2**stage

    def radius(self, stage: int) -> float:
        return self.init_radius * 2**stage

    @property
    def encoder_dims(self) -> List[int]:
        """Encoder output width of each stage (2x, 4x, ..., 32x init_dim)."""
        return [self.init_dim * 2 ** (i + 1) for i in range(self.num_stages)]


@dataclass
class RoFormerConfig:
    """The two 3D-RoFormers (official section ``thdroformer``): #1 on stage-5 nodes, #2 on the NMS superpoints."""

    input_dim: int = 2048  # = last encoder width (32 * init_dim)
    hidden_dim: int = 128
    output_dim: int = 256
    num_heads: int = 4  # not stored in a state dict (see checkpoints.py)
    num_layers: int = 4  # (self, cross) pairs of RoFormer #1
    input_dim2: int = 256  # RoFormer #2 input = voted feature width = output_dim
    num_layers2: int = 4
    k2: Optional[int] = None  # official "dynamic attention" top-k; None (full softmax) is the only supported value

    def blocks(self, second: bool = False) -> List[str]:
        return ["self", "cross"] * (self.num_layers2 if second else self.num_layers)


@dataclass
class VoteConfig:
    """Vote layer (node shift towards overlap) and the greedy NMS that turns voted nodes into superpoints."""

    enabled: bool = True  # official ``inference_use_vote``; False skips voting and NMS (nodes = superpoints)
    mlps: Tuple[int, ...] = (512, 256)
    max_translate_range: Tuple[float, float, float] = (3.0, 3.0, 3.0)  # m, per-axis clamp of the vote offset
    nms_radius: float = 2.4  # m
    # NMS neighbour cap; None = the last stage's neighbour limit, as the official code does.
    nms_neighbor_limit: Optional[int] = None


@dataclass
class CoarseMatchingConfig:
    num_correspondences: int = 256
    dual_normalization: bool = True


@dataclass
class FineMatchingConfig:
    """Sinkhorn fine matching and local-to-global registration (LGR), dustbin variant of RDMNet."""

    num_points_in_patch: int = 128  # official ``model.num_points_in_patch``
    num_sinkhorn_iterations: int = 100
    topk: int = 1
    acceptance_radius: float = 0.6  # m
    mutual: bool = False
    confidence_threshold: float = 0.0
    use_dustbin: bool = True
    correspondence_threshold: int = 3
    num_refinement_steps: int = 5
    # Coarse-to-fine LGR (rdmnet_core.model.lgr): hypothesis chosen and refined selection_steps times at this wider
    # radius first. None / 0 = the official LGR.
    selection_radius: Optional[float] = None  # m
    selection_steps: int = 0
    # Plane-to-plane final solve (rdmnet_core.model.lgr): Gauss-Newton steps over the same correspondences with
    # generalized-ICP plane covariances from each point's patch neighbours. 0 = the official LGR.
    plane_steps: int = 0
    plane_neighbours: int = 8
    plane_epsilon: float = 1e-3
    plane_kernel: Optional[float] = None  # m along the normal (Geman-McClure); None = plain least squares


@dataclass
class ModelConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    roformer: RoFormerConfig = field(default_factory=RoFormerConfig)
    vote: VoteConfig = field(default_factory=VoteConfig)
    coarse_matching: CoarseMatchingConfig = field(default_factory=CoarseMatchingConfig)
    fine_matching: FineMatchingConfig = field(default_factory=FineMatchingConfig)

    def validate(self) -> None:
        """Raise ``ValueError`` for width combinations the network cannot be built with."""
        b, r, v = self.backbone, self.roformer, self.vote
        problems = []
        if b.num_stages != 5:
            problems.append(f"backbone.num_stages must be 5 (the RDMNet encoder has 5 stages), got {b.num_stages}")
        if len(b.neighbor_limits) != b.num_stages:
            problems.append(f"backbone.neighbor_limits needs {b.num_stages} values, got {list(b.neighbor_limits)}")
        if b.init_dim % 2 or b.init_dim < 2:
            problems.append(f"backbone.init_dim must be even, got {b.init_dim}")
        # GroupNorm runs on init_dim/2 channels in the first residual block, so every GN width is a multiple of it.
        if b.group_norm < 1 or (b.init_dim // 2) % b.group_norm:
            problems.append(f"backbone.group_norm ({b.group_norm}) must divide init_dim/2 ({b.init_dim // 2})")
        if b.norm_scope not in ("pair", "cloud"):
            problems.append(f"backbone.norm_scope must be 'pair' or 'cloud', got {b.norm_scope!r}")
        if r.input_dim != b.encoder_dims[-1]:
            problems.append(f"roformer.input_dim ({r.input_dim}) must equal the last encoder width {b.encoder_dims[-1]}")
        if r.hidden_dim % r.num_heads:
            problems.append(f"roformer.hidden_dim ({r.hidden_dim}) must be divisible by num_heads ({r.num_heads})")
        if (r.hidden_dim // r.num_heads) % 2:
            problems.append("roformer head width (hidden_dim/num_heads) must be even for the rotary encoding")
        if r.input_dim2 != r.output_dim:
            problems.append(f"roformer.input_dim2 ({r.input_dim2}) must equal roformer.output_dim ({r.output_dim})")
        if r.k2 is not None:
            problems.append("roformer.k2 (dynamic top-k attention) is not supported; use null")
        if len(v.max_translate_range) != 3:
            problems.append("vote.max_translate_range needs 3 values")
        if len(v.mlps) < 1:
            problems.append("vote.mlps needs at least one width")
        if problems:
            raise ValueError("invalid RDMNet model config:\n  " + "\n  ".join(problems))


@dataclass
class RansacConfig:
    """RANSAC over the fine correspondences (the official ``ransac`` section; Open3D defaults of the reference)."""

    distance_threshold: float = 0.3  # m
    num_points: int = 4
    num_iterations: int = 50000
    seed: int = 0


@dataclass
class InferenceConfig:
    """How the Registrar turns two raw scans into a transform."""

    # Voxel size of the initial downsampling of raw scans (register(..., voxelize=True)). None = the backbone's
    # init_voxel_size, which is what the network was trained on (the official preprocessing used 0.3 m).
    voxel_size: Optional[float] = None
    estimator: str = "lgr"  # "lgr" (the network's local-to-global registration) or "ransac"
    ransac: RansacConfig = field(default_factory=RansacConfig)
    # Input checks: below these counts the result is flagged failed instead of running the network.
    min_points: int = 100  # per cloud after voxelization
    min_nodes: int = 3  # per cloud at the coarsest stage
    # Confidence (see registration.py): fine correspondences whose residual under the final transform is below
    # inlier_radius are inliers; confidence = inlier_ratio * (1 - exp(-num_inliers / confidence_count_scale)).
    inlier_radius: float = 0.6  # m, the RDMNet acceptance radius
    confidence_count_scale: float = 30.0
    min_inliers: int = 10  # fewer inliers -> success = False
    # torch intra-op threads during register(); 0 leaves torch's setting alone. Restored after every call.
    num_threads: int = 0
    # Also register the pair in the swapped order and keep the answer more likely right (Registrar.register): a
    # network trained on one order of pairs learns the direction of travel. Twice the network time.
    symmetric: bool = False
    # When the answer is failed or below the calibrated confidence threshold, the pair again with the source turned
    # about z by each of these angles (deg): the network knows the yaw range of its training augmentation only.
    yaw_hypotheses_deg: Tuple[float, ...] = ()
    # With them, the source moved along its x axis (the vehicle's forward axis, REP-103) by each of these distances
    # (m): a network that collapses to near-zero motion on a self-similar road registers the pair from a shifted start.
    shift_hypotheses_m: Tuple[float, ...] = ()
    # Then this many more passes from the answer: the source moved by it, registered again (the same orders), the
    # result composed. The network is most precise on nearly aligned pairs. Each pass costs the first's time.
    refine_passes: int = 0

    def validate(self) -> None:
        if self.refine_passes < 0:
            raise ValueError(f"inference.refine_passes must be >= 0, got {self.refine_passes}")
        if self.estimator not in ("lgr", "ransac"):
            raise ValueError(f"inference.estimator must be 'lgr' or 'ransac', got {self.estimator!r}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise ValueError(f"inference.voxel_size must be > 0 or null, got {self.voxel_size}")


@dataclass
class RDMNetConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    inference: InferenceConfig = field(default_factory=InferenceConfig)

    def validate(self) -> "RDMNetConfig":
        self.model.validate()
        self.inference.validate()
        return self

    @property
    def input_voxel_size(self) -> float:
        v = self.inference.voxel_size
        return self.model.backbone.init_voxel_size if v is None else v

    def replace_model(self, **sections: Any) -> "RDMNetConfig":
        return dataclasses.replace(self, model=dataclasses.replace(self.model, **sections))


def config_from_dict(data: Dict[str, Any], *, where: str = "config") -> RDMNetConfig:
    """Build and validate an :class:`RDMNetConfig` from a mapping with ``model`` / ``inference`` sections."""
    data = dict(data or {})
    for name in _OTHER_SECTIONS:
        data.pop(name, None)
    cfg = config_io.from_dict(RDMNetConfig, data, where=where)
    return cfg.validate()


def load_rdmnet_config(path: Union[str, Path]) -> RDMNetConfig:
    """Load a YAML file; a bare name (``rdmnet_kitti.yaml``) is looked up in the package's config folders."""
    from ..resources import config_path

    p = config_path(str(path))
    return config_from_dict(config_io.load_yaml(p), where=str(p))


def official_kitti_config() -> RDMNetConfig:
    """The official RDMNet KITTI architecture (loads the published ``rdmnet.pth.tar`` unchanged)."""
    return load_rdmnet_config("rdmnet_kitti.yaml")


def config_to_dict(cfg: RDMNetConfig) -> Dict[str, Any]:
    return config_io.to_dict(cfg)
