"""RDMNet training losses on hand-made cases: the right assignment gives the minimum, a wrong one a higher loss."""
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rdmnet_core.model.sinkhorn import LearnableLogOptimalTransport
from rdmnet_core.train.augment import AugmentConfig, augment_pair
from rdmnet_core.train.datasets import select_pairs
from rdmnet_core.train.losses import (LossConfig, balanced_bce, coarse_circle_loss, gap_loss, gap_loss_labels,
                                      node_on_cloud_loss, partner_within, vote_chamfer_loss)


def _patches(k=8, seed=0):
    """One patch pair: src = ref points (GT-aligned), masks with two padded slots."""
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand((1, k, 3), generator=g) * 10.0
    masks = torch.ones((1, k), dtype=torch.bool)
    masks[:, -2:] = False
    return ref, ref.clone(), masks, masks.clone()


def _log_scores_for(perm, k, confident=8.0):
    """Sinkhorn output whose matching of ref row i is src column perm[i]."""
    scores = torch.full((1, k, k), -confident)
    scores[0, torch.arange(k), perm] = confident
    return scores


def test_gap_loss_labels_nearest_or_dustbin():
    ref, src, rm, sm = _patches()
    src = src.clone()
    src[0, 0] += 5.0  # ref point 0 loses its partner -> dustbin (index k)
    row, col = gap_loss_labels(ref, src, rm, sm, 0.6)
    k = ref.shape[1]
    assert row[0, 0] == k and col[0, 0] == k
    assert torch.equal(row[0, 1:6], torch.arange(1, 6))
    assert torch.all(row[0, 6:] == k)  # padded rows point to the dustbin (and are dropped by the loss)


def test_gap_loss_minimum_at_correct_assignment():
    k = 8
    ref, src, rm, sm = _patches(k)
    ot = LearnableLogOptimalTransport(50)
    identity = torch.arange(k)
    swapped = identity.clone()
    swapped[[1, 2]] = swapped[[2, 1]]
    perfect = gap_loss(ot(_log_scores_for(identity, k), rm, sm), ref, src, rm, sm)
    wrong = gap_loss(ot(_log_scores_for(swapped, k), rm, sm), ref, src, rm, sm)
    assert perfect.item() < 0.05  # every positive beats every negative by more than the 0.5 margin
    assert wrong.item() > perfect.item() + 0.1
    # gradient pushes the swapped pair back: increasing the true score lowers the loss
    s = _log_scores_for(swapped, k).requires_grad_(True)
    gap_loss(ot(s, rm, sm), ref, src, rm, sm).backward()
    assert s.grad[0, 1, 1] < 0 and s.grad[0, 1, 2] > 0


def test_gap_loss_ignores_padded_entries():
    k = 8
    ref, src, rm, sm = _patches(k)
    ot = LearnableLogOptimalTransport(20)
    s1 = _log_scores_for(torch.arange(k), k)
    s2 = s1.clone()
    s2[0, -2:, :] = 123.0  # garbage in padded rows/cols must not change the loss
    s2[0, :, -2:] = -55.0
    a = gap_loss(ot(s1, rm, sm), ref, src, rm, sm)
    b = gap_loss(ot(s2, rm, sm), ref, src, rm, sm)
    assert a.item() == pytest.approx(b.item(), abs=1e-5)


def _unit(x):
    return F.normalize(x, dim=1)


def test_circle_loss_prefers_matching_features():
    g = torch.Generator().manual_seed(1)
    base = _unit(torch.randn(6, 16, generator=g))
    corr = torch.stack([torch.arange(6), torch.arange(6)], 1)
    overlaps = torch.full((6,), 0.8)
    cfg = LossConfig()
    good = coarse_circle_loss(base, base.clone(), corr, overlaps, cfg)
    perm = torch.tensor([1, 0, 3, 2, 5, 4])
    bad = coarse_circle_loss(base, base[perm], corr, overlaps, cfg)
    assert good.item() < bad.item()
    # the identical-feature case: positives at distance ~0 < positive margin, negatives far -> near-zero loss
    assert good.item() < 0.2 * bad.item()


def test_circle_loss_no_pairs_is_zero_with_graph():
    f = _unit(torch.randn(4, 8)).requires_grad_(True)
    loss = coarse_circle_loss(f, f, torch.zeros((0, 2), dtype=torch.long), torch.zeros(0), LossConfig())
    assert loss.item() == 0.0
    loss.backward()


def test_balanced_bce_is_class_balanced():
    labels = torch.tensor([1.0] + [0.0] * 9)
    right = torch.tensor([5.0] + [-5.0] * 9)
    wrong = -right
    assert balanced_bce(right, labels) < balanced_bce(wrong, labels)
    # flipping every negative costs as much as flipping the single positive (the classes weigh the same)
    only_pos_wrong = right.clone()
    only_pos_wrong[0] = -5.0
    only_neg_wrong = right.clone()
    only_neg_wrong[1:] = 5.0
    assert balanced_bce(only_pos_wrong, labels).item() == pytest.approx(balanced_bce(only_neg_wrong, labels).item(),
                                                                        rel=1e-5)


def test_vote_and_node_on_cloud_losses():
    g = torch.Generator().manual_seed(2)
    ref = torch.rand((20, 3), generator=g) * 20
    mask = torch.ones(20, dtype=torch.bool)
    assert vote_chamfer_loss(ref, ref.clone(), mask, mask).item() < 1e-5
    shifted = ref + torch.tensor([0.5, 0.0, 0.0])
    assert vote_chamfer_loss(ref, shifted, mask, mask).item() > 0.3
    cloud = torch.rand((500, 3), generator=g) * 20
    cloud[:, 2] = 0.0  # a ground plane
    on = cloud[:30].clone()
    off = on + torch.tensor([0.0, 0.0, 3.0])
    assert node_on_cloud_loss(on, cloud).item() < 1e-5
    assert node_on_cloud_loss(off, cloud).item() > 1.0
    v = off.clone().requires_grad_(True)
    node_on_cloud_loss(v, cloud).backward()
    assert torch.all(v.grad[:, 2] > 0)  # gradient descent moves the nodes down onto the cloud


def test_partner_within():
    q = torch.tensor([[0.0, 0, 0], [5.0, 0, 0]])
    s = torch.tensor([[0.5, 0, 0]])
    assert partner_within(q, s, 0.6).tolist() == [True, False]


def test_select_pairs_fcgf_rule():
    x = np.arange(60, dtype=float) * 1.5  # 1.5 m per frame
    pos = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    pairs = select_pairs(pos, 10.0)
    # frame 7 is the first > 10 m (10.5 m) from frame 0 -> pair (0, 6); next search starts at frame 7
    assert pairs[0] == (0, 6) and pairs[1] == (7, 13)
    d = [pos[j, 0] - pos[i, 0] for i, j in pairs]
    assert all(8.5 <= v <= 10.0 for v in d)
    assert select_pairs(pos[:3], 10.0) == []
    # overlapping sampling: a search from every 2nd frame, same spacing rule
    dense = select_pairs(pos, 10.0, start_stride=2)
    assert dense[:3] == [(0, 6), (2, 8), (4, 10)]
    assert len(dense) == len(range(0, 60 - 7, 2)) and set(pairs) <= set(select_pairs(pos, 10.0, start_stride=1))


def test_augmentation_keeps_the_transform_exact():
    rng = np.random.default_rng(0)
    src = rng.uniform(-20, 20, (200, 3)).astype(np.float32)
    T = np.eye(4)
    T[:3, 3] = [9.0, 1.0, 0.2]
    c, s = np.cos(0.1), np.sin(0.1)
    T[:2, :2] = [[c, -s], [s, c]]
    ref = (src @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    cfg = AugmentConfig(noise=0.0)
    for seed in range(5):
        r, sp, T2 = augment_pair(ref, src, T, cfg, np.random.default_rng(seed))
        assert np.abs(sp @ T2[:3, :3].T + T2[:3, 3] - r).max() < 1e-3
        assert not np.allclose(r, ref)
