"""Training-mode pass of RDMNet (the official ``model.training`` branch) and its loss terms.

``RDMNet.forward`` is the inference path (coarse matching picks patch pairs, LGR estimates the pose). Training
differs after the superpoints: the Sinkhorn runs on up to ``num_targets`` (128) *ground-truth* superpoint pairs
with overlap > 0.1 (``SuperPointTargetGenerator``) instead of the predicted ones, and no pose is estimated. This
module runs the model's own sub-modules in that order; :class:`TrainingModule` wraps model + losses in one
``nn.Module`` so one call gives the loss (what a data-parallel wrapper needs).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..model.matching import SuperPointTargetGenerator, get_node_correspondences, point_to_node_partition
from ..model.rdmnet import RDMNet, fine_patch_scores
from ..model.vote import nms_mask
from ..ops import Pyramid, build_pyramid
from .losses import (LossConfig, apply_transform, balanced_bce, coarse_circle_loss, gap_loss, node_on_cloud_loss,
                     partner_within, total_loss, vote_chamfer_loss)

__all__ = ["PairBatch", "collate_pair", "make_collate", "TrainingModule", "TargetConfig"]


@dataclass
class PairBatch:
    """One stacked [ref; src] pair ready for the network (batch size 1, as the reference)."""

    pyramid: Pyramid
    feats: Tensor  # (N1, input_dim) ones
    transform: Tensor  # (4, 4) float32 src -> ref
    index: int

    def to(self, device) -> "PairBatch":
        return PairBatch(self.pyramid.to(device), self.feats.to(device), self.transform.to(device), self.index)


def collate_pair(items, backbone) -> PairBatch:
    """DataLoader collate (runs in the worker): the neighbourhood pyramid of the single pair in ``items``."""
    if len(items) != 1:
        raise ValueError(f"RDMNet trains with batch size 1 (stacked pairs), got {len(items)}")
    it = items[0]
    ref = torch.from_numpy(np.ascontiguousarray(it["ref_points"]))
    src = torch.from_numpy(np.ascontiguousarray(it["src_points"]))
    pyr = build_pyramid(ref, src, backbone.num_stages, backbone.init_voxel_size, backbone.init_radius,
                        list(backbone.neighbor_limits))
    feats = torch.ones((pyr.points[0].shape[0], backbone.input_dim), dtype=torch.float32)
    return PairBatch(pyr, feats, torch.from_numpy(np.asarray(it["transform"], dtype=np.float32)), int(it["index"]))


class _Collate:
    """Picklable collate for DataLoader workers."""

    def __init__(self, backbone) -> None:
        self.backbone = backbone

    def __call__(self, items) -> PairBatch:
        return collate_pair(items, self.backbone)


def make_collate(backbone) -> _Collate:
    return _Collate(backbone)


@dataclass
class TargetConfig:
    num_targets: int = 128  # GT superpoint pairs fed to Sinkhorn per step
    overlap_threshold: float = 0.1


class TrainingModule(nn.Module):
    """``RDMNet`` + training forward + losses. ``forward(batch, generator)`` -> (total loss, dict of float terms)."""

    def __init__(self, model: RDMNet, losses: Optional[LossConfig] = None, targets: Optional[TargetConfig] = None):
        super().__init__()
        self.model = model
        self.loss_cfg = losses or LossConfig()
        t = targets or TargetConfig()
        self.target_generator = SuperPointTargetGenerator(t.num_targets, t.overlap_threshold)

    def forward(self, batch: PairBatch, generator: Optional[torch.Generator] = None):
        terms = self.loss_terms(batch, generator)
        loss = total_loss(terms, self.loss_cfg)
        stats = {k: float(v.detach()) for k, v in terms.items()}
        stats["loss"] = float(loss.detach())
        return loss, stats

    def loss_terms(self, batch: PairBatch, generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
        m, cfg, lc = self.model, self.model.cfg, self.loss_cfg
        pyr, T = batch.pyramid, batch.transform
        n_ref_c = int(pyr.lengths[-1][0])
        n_ref_f = int(pyr.lengths[1][0])
        points_c, points_f = pyr.points[-1], pyr.points[1]
        r = lc.positive_radius

        enc_feats = m.encoder(batch.feats, pyr, per_cloud=m.per_cloud_encoder)
        feats_c = enc_feats[-1]
        ref_c, src_c = m.transformer(points_c[:n_ref_c], points_c[n_ref_c:], feats_c[:n_ref_c], feats_c[n_ref_c:])
        feats_c = torch.cat([ref_c, src_c], dim=0)
        n2p_logits = m.proj_n2p_score(feats_c)
        dec = m.decoder(enc_feats, torch.cat([feats_c, n2p_logits], dim=1), pyr)
        feats_f, p2p_logits = dec[:, :-1], dec[:, -1]
        ref_pf, src_pf = points_f[:n_ref_f], points_f[n_ref_f:]
        src_pf_gt = apply_transform(src_pf, T)
        terms: Dict[str, Tensor] = {}

        # Overlap heads (labels: partner of the other cloud within r / 1.2 m under the GT transform).
        p2p_labels = torch.cat([partner_within(ref_pf, src_pf_gt, r), partner_within(src_pf_gt, ref_pf, r)])
        terms["p2p"] = balanced_bce(p2p_logits, p2p_labels)
        ref_nc, src_nc_gt = points_c[:n_ref_c], apply_transform(points_c[n_ref_c:], T)
        n2p_labels = torch.cat([partner_within(ref_nc, src_pf_gt, r), partner_within(src_nc_gt, ref_pf, r)])
        terms["n2p"] = balanced_bce(n2p_logits[:, 0], n2p_labels)

        if cfg.vote.enabled:
            voted_points, voted_feats, _ = m.vote(points_c, feats_c)
            keep = nms_mask(voted_points.detach(), pyr.lengths[-1], cfg.vote.nms_radius, m.nms_neighbor_limit)
        else:
            voted_points, voted_feats = points_c, feats_c
            keep = torch.ones(points_c.shape[0], dtype=torch.bool, device=points_c.device)
        n2n_logits = m.proj_n2n_score(voted_feats)[:, 0]
        ref_v, src_v_gt = voted_points[:n_ref_c], apply_transform(voted_points[n_ref_c:], T)
        n2n_labels = torch.cat([partner_within(ref_v, src_v_gt, lc.n2n_radius),
                                partner_within(src_v_gt, ref_v, lc.n2n_radius)])
        terms["n2n"] = balanced_bce(n2n_logits, n2n_labels)
        if cfg.vote.enabled:
            radius = float(np.sqrt(lc.vote_mask_sq_distance))
            terms["vote"] = vote_chamfer_loss(ref_v, src_v_gt, partner_within(ref_nc, src_nc_gt, radius),
                                              partner_within(src_nc_gt, ref_nc, radius))
            terms["node_on_pc"] = 0.5 * (node_on_cloud_loss(voted_points[:n_ref_c], ref_pf)
                                         + node_on_cloud_loss(voted_points[n_ref_c:], src_pf))
        else:
            terms["vote"] = terms["node_on_pc"] = feats_c.sum() * 0.0

        # Superpoints -> RoFormer #2 -> circle loss on the GT superpoint pairs.
        ref_keep = torch.nonzero(keep[:n_ref_c]).view(-1)
        src_keep = torch.nonzero(keep[n_ref_c:]).view(-1) + n_ref_c
        ref_sp, src_sp = voted_points[ref_keep], voted_points[src_keep]
        ref_sf, src_sf = m.transformer2(ref_sp, src_sp, voted_feats[ref_keep], voted_feats[src_keep])
        ref_sf, src_sf = F.normalize(ref_sf, p=2, dim=1), F.normalize(src_sf, p=2, dim=1)

        k = cfg.fine_matching.num_points_in_patch
        ref_sp_d, src_sp_d = ref_sp.detach(), src_sp.detach()
        _, ref_nm, ref_knn, ref_km = point_to_node_partition(ref_pf, ref_sp_d, k)
        _, src_nm, src_knn, src_km = point_to_node_partition(src_pf, src_sp_d, k)
        ref_knn_pts = _pad_gather(ref_pf, ref_knn)
        src_knn_pts = _pad_gather(src_pf, src_knn)
        gt_corr, gt_ov = get_node_correspondences(ref_sp_d, src_sp_d, ref_knn_pts, src_knn_pts, T, r,
                                                  ref_nm, src_nm, ref_km, src_km)
        terms["coarse"] = coarse_circle_loss(ref_sf, src_sf, gt_corr, gt_ov, lc)
        terms["num_gt_node_pairs"] = torch.tensor(float(gt_corr.shape[0]))

        # Sinkhorn on the GT target pairs -> gap loss.
        t_ref, t_src, _ = self.target_generator(gt_corr, gt_ov, generator)
        ref_f, src_f = feats_f[:n_ref_f], feats_f[n_ref_f:]
        if t_ref.numel():
            scores = fine_patch_scores(ref_f, src_f, ref_knn[t_ref], src_knn[t_src])
            log_scores = m.optimal_transport(scores, ref_km[t_ref], src_km[t_src])
            terms["gap"] = gap_loss(log_scores, ref_knn_pts[t_ref], apply_transform(src_knn_pts[t_src], T),
                                    ref_km[t_ref], src_km[t_src], r, lc.gap_gamma)
        else:
            terms["gap"] = feats_f.sum() * 0.0 + m.optimal_transport.alpha * 0.0
        return terms


def _pad_gather(points: Tensor, indices: Tensor) -> Tensor:
    return torch.cat([points, points.new_zeros((1, points.shape[1]))], dim=0)[indices]
