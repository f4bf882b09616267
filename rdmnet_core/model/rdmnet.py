"""RDMNet assembled from its parts (Shi et al., "RDMNet: Reliable Dense Matching Based Point Cloud Registration for
Autonomous Driving", IEEE T-ITS), in inference mode.

    encoder (KPConv-FPN, 5 stages)
      -> 3D-RoFormer #1 on the stage-5 nodes -> n2p overlap head
      -> decoder (stage-5 feats + n2p logit, skips) -> stage-2 fine feats + p2p overlap logit
      -> vote layer (shift nodes, refine feats) -> n2n overlap head -> greedy NMS -> superpoints
      -> 3D-RoFormer #2 on the superpoints -> L2 normalise
      -> point-to-node partition of the stage-2 points onto the superpoints (patches)
      -> coarse superpoint matching -> Sinkhorn on patch pairs -> local-to-global registration (LGR)

Sub-module names reproduce the official state-dict keys (``encoder.``, ``decoder.``, ``transformer.``, ``vote.``,
``proj_n2n_score.``, ``transformer2.``, ``proj_n2p_score.``, ``optimal_transport.``), registered in the official
order, so the published ``rdmnet.pth.tar`` loads unchanged with a strict check.

Stacked convention of the official code: every stacked tensor is ``[ref; src]`` with per-stage lengths
``[N_ref, N_src]``; the estimated transform maps src -> ref. ``forward`` returns a dict whose keys are the names of
``../shared/golden/golden_README.md`` (``enc_feats_s5``, ``roformer1_ref_feats``, ..., ``estimated_transform``), so
every intermediate can be compared with the reference.
"""
from __future__ import annotations

import contextlib
import time
from typing import Dict, Iterator, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbone import Decoder, Encoder
from .config import ModelConfig, RDMNetConfig
from .lgr import LocalGlobalRegistration
from .matching import SuperPointMatching, point_to_node_partition
from .roformer import RoFormer
from .sinkhorn import LearnableLogOptimalTransport
from .vote import VoteLayer, nms_mask

__all__ = ["RDMNet", "StageTimer", "build_model", "fine_patch_scores"]


class StageTimer:
    """Wall-clock seconds per named stage. On CUDA the device is synchronised around each stage, otherwise the
    asynchronous kernel launches would be charged to whichever later stage happens to wait for them."""

    def __init__(self, device: Optional[torch.device] = None) -> None:
        self.times: Dict[str, float] = {}
        self._sync = device is not None and torch.device(device).type == "cuda"

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if self._sync:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            if self._sync:
                torch.cuda.synchronize()
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0



def _null_stage(name: str):  # noqa: ARG001 - same signature as StageTimer.__call__
    return contextlib.nullcontext()


def fine_patch_scores(ref_feats_f: Tensor, src_feats_f: Tensor, ref_knn_indices: Tensor,
                      src_knn_indices: Tensor) -> Tensor:
    """Patch-pair similarity fed to Sinkhorn: <f_ref, f_src> / sqrt(C) for every (ref point, src point) of each
    matched patch pair. The patch index sentinel (= number of points) gathers a zero row."""
    ref_padded = torch.cat([ref_feats_f, ref_feats_f.new_zeros((1, ref_feats_f.shape[1]))], dim=0)
    src_padded = torch.cat([src_feats_f, src_feats_f.new_zeros((1, src_feats_f.shape[1]))], dim=0)
    ref_patch = ref_padded[ref_knn_indices]  # (P, K, C)
    src_patch = src_padded[src_knn_indices]  # (P, K, C)
    scores = torch.matmul(ref_patch, src_patch.transpose(1, 2))
    scale = ref_feats_f.shape[1] ** 0.5
    # in place (the same bits) where autograd keeps nothing: no second (P, K, K) buffer to allocate and fault in
    return scores / scale if scores.requires_grad else scores.div_(scale)


def _pad_gather(points: Tensor, indices: Tensor) -> Tensor:
    padded = torch.cat([points, points.new_zeros((1, points.shape[1]))], dim=0)
    return padded[indices]


class RDMNet(nn.Module):
    """The RDMNet network for one [ref; src] pair (batch size 1, as the reference)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if isinstance(cfg, RDMNetConfig):
            cfg = cfg.model
        cfg.validate()
        self.cfg = cfg
        b, r, v, fm = cfg.backbone, cfg.roformer, cfg.vote, cfg.fine_matching
        # Registration order = the official state-dict order (manifest_full.json).
        self.encoder = Encoder(b.input_dim, b.init_dim, b.kernel_size, b.init_radius, b.init_sigma, b.group_norm)
        self.decoder = Decoder(b.init_dim, r.output_dim, b.output_dim, b.group_norm)
        self.transformer = RoFormer(r.input_dim, r.hidden_dim, r.output_dim, r.num_heads, r.num_layers)
        self.vote = VoteLayer(r.output_dim, list(v.mlps), list(v.max_translate_range))
        self.proj_n2n_score = nn.Linear(r.output_dim, 1)
        self.transformer2 = RoFormer(r.input_dim2, r.hidden_dim, r.output_dim, r.num_heads, r.num_layers2)
        self.proj_n2p_score = nn.Linear(r.output_dim, 1)
        self.optimal_transport = LearnableLogOptimalTransport(fm.num_sinkhorn_iterations)
        # Parameter-free steps (not in the state dict).
        self.coarse_matching = SuperPointMatching(cfg.coarse_matching.num_correspondences,
                                                  cfg.coarse_matching.dual_normalization)
        self.fine_matching = LocalGlobalRegistration(
            fm.topk, fm.acceptance_radius, fm.mutual, fm.confidence_threshold, fm.use_dustbin,
            fm.correspondence_threshold, fm.num_refinement_steps, selection_radius=fm.selection_radius,
            selection_steps=fm.selection_steps, plane_steps=fm.plane_steps, plane_neighbours=fm.plane_neighbours,
            plane_epsilon=fm.plane_epsilon, plane_kernel=fm.plane_kernel)

    @property
    def nms_neighbor_limit(self) -> int:
        limit = self.cfg.vote.nms_neighbor_limit
        return int(self.cfg.backbone.neighbor_limits[-1] if limit is None else limit)

    @property
    def per_cloud_encoder(self) -> bool:
        """The encoder normalises each cloud on its own (``backbone.norm_scope: cloud``): see :meth:`encode`."""
        return self.cfg.backbone.norm_scope == "cloud"

    def encode(self, pyramid, feats: Optional[Tensor] = None) -> List[Tensor]:
        """The encoder's five stage features of ONE cloud (its own pyramid, ``ops.build_cloud_pyramid``). With a
        per-cloud encoder they are that cloud's rows of any pair's encoding, so they can be kept and passed to
        :meth:`forward` as ``encodings``."""
        if feats is None:
            feats = torch.ones((pyramid.points[0].shape[0], self.cfg.backbone.input_dim), dtype=torch.float32,
                               device=pyramid.points[0].device)
        return self.encoder(feats, pyramid, per_cloud=self.per_cloud_encoder)

    def forward(self, pyramid, feats: Tensor, timer: Optional[StageTimer] = None,
                encodings: Optional[Sequence[Sequence[Tensor]]] = None) -> Dict[str, Tensor]:
        """pyramid: ``rdmnet_core.ops.Pyramid`` of the stacked pair; feats: (N1, input_dim) input features (ones).
        ``encodings``: (ref, src) per-cloud encoder outputs (:meth:`encode`, a per-cloud encoder only), used in
        place of running the encoder on the pair.

        Returns the golden-named outputs; ``estimated_transform`` (4, 4) maps src -> ref.
        """
        stage = timer if timer is not None else _null_stage
        cfg = self.cfg
        out: Dict[str, Tensor] = {}
        n_ref_c = int(pyramid.lengths[-1][0])
        n_ref_f = int(pyramid.lengths[1][0])
        points_c = pyramid.points[-1]
        points_f = pyramid.points[1]

        if encodings is not None:
            if not self.per_cloud_encoder:
                raise ValueError("encodings of single clouds need a per-cloud encoder (backbone.norm_scope: cloud); "
                                 "this model normalises over the pair")
            enc_feats = [torch.cat([r, s], 0) for r, s in zip(*encodings)]
        else:
            with stage("encoder"):
                enc_feats = self.encoder(feats, pyramid, per_cloud=self.per_cloud_encoder)
        for i, f in enumerate(enc_feats):
            out[f"enc_feats_s{i + 1}"] = f
        feats_c = enc_feats[-1]

        with stage("roformer1"):
            ref_feats_c, src_feats_c = self.transformer(
                points_c[:n_ref_c], points_c[n_ref_c:], feats_c[:n_ref_c], feats_c[n_ref_c:])
            feats_c = torch.cat([ref_feats_c, src_feats_c], dim=0)
            if self.transformer.exact:  # official: per cloud on (1, N, C) (rounds differently, see roformer.py)
                n2p_logits = torch.cat([self.proj_n2p_score(ref_feats_c.unsqueeze(0))[0],
                                        self.proj_n2p_score(src_feats_c.unsqueeze(0))[0]], dim=0)
            else:
                n2p_logits = self.proj_n2p_score(feats_c)  # (N5, 1)
        out["roformer1_ref_feats"], out["roformer1_src_feats"] = ref_feats_c, src_feats_c
        out["n2p_ref_logits"], out["n2p_src_logits"] = n2p_logits[:n_ref_c, 0], n2p_logits[n_ref_c:, 0]

        with stage("decoder"):
            dec_feats = self.decoder(enc_feats, torch.cat([feats_c, n2p_logits], dim=1), pyramid)
        out["dec_feats_s2"] = dec_feats
        feats_f = dec_feats[:, :-1]
        p2p_scores = torch.clamp(torch.sigmoid(dec_feats[:, -1]), 0.0, 1.0)
        out["p2p_ref_scores"], out["p2p_src_scores"] = p2p_scores[:n_ref_f], p2p_scores[n_ref_f:]

        with stage("vote_nms"):
            if cfg.vote.enabled:
                voted_points, voted_feats, vote_raw = self.vote(points_c, feats_c)
                out["vote_ctr_reg_out"] = vote_raw
                keep = nms_mask(voted_points, pyramid.lengths[-1], cfg.vote.nms_radius, self.nms_neighbor_limit)
            else:  # official inference_use_vote=False: the nodes themselves are the superpoints
                voted_points, voted_feats = points_c, feats_c
                keep = torch.ones(points_c.shape[0], dtype=torch.bool, device=points_c.device)
            # per cloud, as the official code (one GEMM over both clouds rounds a few rows differently)
            n2n_logits = torch.cat([self.proj_n2n_score(voted_feats[:n_ref_c]),
                                    self.proj_n2n_score(voted_feats[n_ref_c:])], dim=0)[:, 0]
        out["voted_points"], out["voted_feats"] = voted_points, voted_feats
        out["n2n_ref_logits"], out["n2n_src_logits"] = n2n_logits[:n_ref_c], n2n_logits[n_ref_c:]
        out["nms_mask"] = keep
        ref_keep = torch.nonzero(keep[:n_ref_c]).view(-1)
        src_keep = torch.nonzero(keep[n_ref_c:]).view(-1)
        out["nms_kept_ref_indices"], out["nms_kept_src_indices"] = ref_keep, src_keep
        ref_points_c = voted_points[:n_ref_c][ref_keep]
        src_points_c = voted_points[n_ref_c:][src_keep]
        out["superpoints_ref"], out["superpoints_src"] = ref_points_c, src_points_c
        # sigmoid per cloud as the official code: its vectorised body and scalar tail round differently, so the
        # bits of an entry depend on the length of the tensor it is computed in
        out["superpoint_ref_n2p_scores"] = torch.sigmoid(n2p_logits[:n_ref_c, 0])[ref_keep]
        out["superpoint_src_n2p_scores"] = torch.sigmoid(n2p_logits[n_ref_c:, 0])[src_keep]
        out["superpoint_ref_n2n_scores"] = torch.sigmoid(n2n_logits[:n_ref_c])[ref_keep]
        out["superpoint_src_n2n_scores"] = torch.sigmoid(n2n_logits[n_ref_c:])[src_keep]

        with stage("roformer2"):
            ref_feats_c, src_feats_c = self.transformer2(
                ref_points_c, src_points_c, voted_feats[:n_ref_c][ref_keep], voted_feats[n_ref_c:][src_keep])
            ref_feats_c_norm = F.normalize(ref_feats_c, p=2, dim=1)
            src_feats_c_norm = F.normalize(src_feats_c, p=2, dim=1)
        out["roformer2_ref_feats"], out["roformer2_src_feats"] = ref_feats_c, src_feats_c
        out["superpoint_ref_feats_norm"], out["superpoint_src_feats_norm"] = ref_feats_c_norm, src_feats_c_norm

        ref_points_f, src_points_f = points_f[:n_ref_f], points_f[n_ref_f:]
        ref_feats_f, src_feats_f = feats_f[:n_ref_f], feats_f[n_ref_f:]
        k = cfg.fine_matching.num_points_in_patch
        with stage("point_to_node"):
            ref_p2n, ref_node_masks, ref_knn_idx, ref_knn_masks = point_to_node_partition(ref_points_f, ref_points_c, k)
            src_p2n, src_node_masks, src_knn_idx, src_knn_masks = point_to_node_partition(src_points_f, src_points_c, k)
        for side, vals in (("ref", (ref_p2n, ref_node_masks, ref_knn_idx, ref_knn_masks)),
                           ("src", (src_p2n, src_node_masks, src_knn_idx, src_knn_masks))):
            for name, val in zip(("point_to_node", "node_masks", "node_knn_indices", "node_knn_masks"), vals):
                out[f"p2n_{side}_{name}"] = val

        with stage("coarse_matching"):
            ref_corr, src_corr, corr_scores = self.coarse_matching(
                ref_feats_c_norm, src_feats_c_norm, ref_node_masks, src_node_masks)
        out["coarse_ref_node_corr_indices"], out["coarse_src_node_corr_indices"] = ref_corr, src_corr
        out["coarse_node_corr_scores"] = corr_scores

        with stage("sinkhorn"):
            ref_corr_knn_idx = ref_knn_idx[ref_corr]  # (P, K) local stage-2 indices, sentinel = N2_ref
            src_corr_knn_idx = src_knn_idx[src_corr]
            ref_corr_knn_masks = ref_knn_masks[ref_corr]
            src_corr_knn_masks = src_knn_masks[src_corr]
            ref_corr_knn_points = _pad_gather(ref_points_f, ref_corr_knn_idx)
            src_corr_knn_points = _pad_gather(src_points_f, src_corr_knn_idx)
            scores = fine_patch_scores(ref_feats_f, src_feats_f, ref_corr_knn_idx, src_corr_knn_idx)
            log_scores = self.optimal_transport(scores, ref_corr_knn_masks, src_corr_knn_masks)
        out["ot_input_scores"], out["ot_output_log_scores"] = scores, log_scores
        # Kept for estimators that re-use the patches (RANSAC over the same correspondences).
        out["ref_corr_knn_points"], out["src_corr_knn_points"] = ref_corr_knn_points, src_corr_knn_points
        out["ref_corr_knn_masks"], out["src_corr_knn_masks"] = ref_corr_knn_masks, src_corr_knn_masks

        with stage("lgr"):
            ref_fine, src_fine, fine_scores, transform = self.fine_matching(
                ref_corr_knn_points, src_corr_knn_points, ref_corr_knn_masks, src_corr_knn_masks,
                log_scores, corr_scores, ref_patch_ids=ref_corr, src_patch_ids=src_corr)
        out["fine_ref_corr_points"], out["fine_src_corr_points"] = ref_fine, src_fine
        out["fine_corr_scores"] = fine_scores
        out["estimated_transform"] = transform
        return out


def build_model(cfg) -> RDMNet:
    """``RDMNet`` from an ``RDMNetConfig`` or a ``ModelConfig``."""
    return RDMNet(cfg.model if isinstance(cfg, RDMNetConfig) else cfg)
