"""KPConv-FPN encoder and RDMNet decoder against the official code's golden outputs (reduced checkpoint), plus
KPConv unit checks against a textbook dense implementation."""
import json

import numpy as np
import pytest
import torch

from golden_utils import PAIRS, load_golden, load_reduced_config, load_reduced_state_dict, requires_golden_kernels, \
    stacked_head_rows, sub_state_dict
from rdmnet_core.model import kpconv as kp
from rdmnet_core.model import kpconv_neighbors as kpn
from rdmnet_core.model.backbone import Decoder, Encoder
from rdmnet_core.ops import build_pyramid

# Tolerances: golden_README.md section 5 suggests 1e-4 relative / 1e-5 absolute for a faithful float32
# re-implementation; rounding errors grow with the feature scale through 15 normalised layers, so the absolute bound
# scales with the array's largest magnitude. Measured spread against the golden run across kernel settings (AMD EPYC
# without AVX-512: default = ATEN_CPU_CAPABILITY=avx2 = MKL_ENABLE_INSTRUCTIONS=AVX2, and ATEN_CPU_CAPABILITY=default): the
# worst array used 0.50 of the suggested bound (encoder stage 5, 4.8e-5 absolute at a largest entry of ~29), so the
# bound is twice it, 2e-4 relative / max(2e-5, 4e-6 x max|g|): the worst is at 1/4 (4x margin). A real regression
# (a wrong weight, a wrong neighbour) moves features by 1e-2 or more.
RTOL, ATOL = 2e-4, 2e-5
ATOL_OF_MAX = 4e-6
# p2p overlap scores (sigmoids in [0, 1]): measured up to 6.6e-7 absolute; bound 3e-6 (4.5x).
P2P_ATOL = 3e-6


def assert_close(actual, desired):
    desired = np.asarray(desired)
    atol = max(ATOL, ATOL_OF_MAX * float(np.abs(desired).max()))
    np.testing.assert_allclose(actual, desired, rtol=RTOL, atol=atol)


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The CPUs here are shared: 2 OpenMP threads on a busy core pair run ~10x slower than one thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _build(cfg):
    b, r = cfg["backbone"], cfg["thdroformer"]
    enc = Encoder(b["input_dim"], b["init_dim"], b["kernel_size"], b["init_radius"], b["init_sigma"],
                  b["group_norm"])
    dec = Decoder(b["init_dim"], r["output_dim"], b["output_dim"], b["group_norm"])
    return enc, dec


@pytest.fixture(scope="module")
def reduced(golden_dir):
    cfg = load_reduced_config(golden_dir)
    enc, dec = _build(cfg)
    sd = load_reduced_state_dict(golden_dir)
    enc.load_state_dict(sub_state_dict(sd, "encoder"), strict=True)
    dec.load_state_dict(sub_state_dict(sd, "decoder"), strict=True)
    return cfg, enc.eval(), dec.eval()


_ENCODED = {}


def _encode(golden_dir, reduced, pair):
    """Pyramid (own, proven equal to golden in test_ops) + reduced-encoder outputs of a pair, cached per module."""
    if pair not in _ENCODED:
        cfg, enc, _ = reduced
        g = load_golden(golden_dir, pair)
        pts = torch.from_numpy(np.array(g["points_s1"]))
        n_ref = int(g["lengths_s1"][0])
        pyr = build_pyramid(pts[:n_ref], pts[n_ref:], 5, 0.3, 1.275, cfg["neighbor_limits"])
        with torch.no_grad():
            feats = enc(torch.ones(pts.shape[0], 1), pyr)
        _ENCODED[pair] = (g, pyr, feats)
    return _ENCODED[pair]


def _manifest_backbone(golden_dir, name):
    with open(golden_dir / name) as f:
        m = json.load(f)
    return {e["key"]: (tuple(e["shape"]), e["kind"]) for e in m["state_dict"]
            if e["key"].startswith(("encoder.", "decoder."))}


def _our_keys(enc, dec):
    out = {}
    for prefix, mod in (("encoder.", enc), ("decoder.", dec)):
        buffers = {n for n, _ in mod.named_buffers()}
        for k, v in mod.state_dict().items():
            out[prefix + k] = (tuple(v.shape), "buffer" if k in buffers else "parameter")
    return out


def test_state_dict_names_match_official_manifests(golden_dir):
    full = _manifest_backbone(golden_dir, "manifest_full.json")
    enc, dec = Encoder(1, 64, 15, 1.275, 0.6, 32), Decoder(64, 256, 256, 32)
    assert _our_keys(enc, dec) == full
    reduced = _manifest_backbone(golden_dir, "manifest_reduced.json")
    assert _our_keys(*_build(load_reduced_config(golden_dir))) == reduced
    assert sum(p.numel() for p in enc.parameters()) == 20192768  # manifest parameters_per_top_level_module
    assert sum(p.numel() for p in dec.parameters()) == 2300417


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_encoder_matches_golden(golden_dir, reduced, pair):
    g, pyr, feats = _encode(golden_dir, reduced, pair)
    assert [f.shape[1] for f in feats] == [32, 64, 128, 256, 512]
    for i in range(4):
        s = i + 1
        ref_rows, src_rows = stacked_head_rows(feats[i].numpy(), pyr.lengths[i])
        assert_close(ref_rows, g[f"enc_feats_s{s}_ref_first32"])
        assert_close(src_rows, g[f"enc_feats_s{s}_src_first32"])
        x = feats[i].double()
        np.testing.assert_allclose([x.sum().item(), x.abs().sum().item()], g[f"enc_feats_s{s}_sum"], rtol=1e-6)
    assert_close(feats[4].numpy(), g["enc_feats_s5"])


def test_decoder_matches_golden(golden_dir, reduced):
    """Decoder fed with the golden RoFormer #1 output + n2p logit (last channel), pair A."""
    _, _, dec = reduced
    g, pyr, feats = _encode(golden_dir, reduced, "A")
    roformer = np.concatenate([g["roformer1_ref_feats"], g["roformer1_src_feats"]])
    n2p = np.concatenate([g["n2p_ref_logits"], g["n2p_src_logits"]])[:, None]
    feats_s5 = torch.from_numpy(np.concatenate([roformer, n2p], 1))
    with torch.no_grad():
        x4, x3, x2 = dec.forward_stages(feats, feats_s5, pyr)
        assert torch.equal(dec(feats, feats_s5, pyr), x2)
    assert_close(x2.numpy(), g["dec_feats_s2"])
    for name, x, stage in (("s3", x3, 2), ("s4", x4, 3)):
        ref_rows, src_rows = stacked_head_rows(x.numpy(), pyr.lengths[stage])
        assert_close(ref_rows, g[f"dec_feats_{name}_ref_first32"])
        assert_close(src_rows, g[f"dec_feats_{name}_src_first32"])
        xd = x.double()
        np.testing.assert_allclose([xd.sum().item(), xd.abs().sum().item()], g[f"dec_feats_{name}_sum"], rtol=1e-6)
    # channel 64 is the p2p overlap logit
    p2p = torch.sigmoid(x2[:, -1]).clamp(0, 1).numpy()
    n_ref = int(pyr.lengths[1][0])
    np.testing.assert_allclose(p2p[:n_ref], g["p2p_ref_scores"], atol=P2P_ATOL)
    np.testing.assert_allclose(p2p[n_ref:], g["p2p_src_scores"], atol=P2P_ATOL)


def _dense_kpconv(conv, s_feats, q_points, s_points, nbr):
    """Textbook formula with the full (M, H, K, 3) and (M, H, K, C) tensors (reference for the chunked one)."""
    sp = torch.cat([s_points, torch.full((1, 3), 1e6)])
    sf = torch.cat([s_feats, torch.zeros(1, s_feats.shape[1])])
    rel = sp[nbr] - q_points[:, None]
    d = torch.sqrt(((rel[:, :, None] - conv.kernel_points) ** 2).sum(-1))
    w = torch.clamp(1 - d / conv.sigma, min=0)  # (M, H, K)
    f = sf[nbr]  # (M, H, C)
    out = torch.einsum("mhk,mhc,kco->mo", w, f, conv.weights)
    n = (f.sum(-1) > 0).sum(-1).clamp(min=1)
    return out / n[:, None] + conv.bias


def test_kpconv_matches_dense_formula_and_is_chunk_invariant(monkeypatch):
    torch.manual_seed(0)
    s_points = torch.rand(300, 3) * 4
    q_points = s_points[::3].clone()
    s_feats = torch.randn(300, 8)
    s_feats[:40] = -s_feats[:40].abs()  # negative feature sums: must not be counted as neighbours
    conv = kp.KPConv(8, 5, 15, 1.0, 0.5)
    torch.nn.init.normal_(conv.bias)
    d2 = torch.cdist(q_points, s_points)
    nbr = torch.where(d2 < 1.0, torch.arange(300).expand(100, 300), torch.tensor(300))
    nbr = torch.sort(nbr, dim=1).values[:, :40]  # padded with the sentinel 300
    nbr[7] = 300  # a row with no real neighbour: bias only
    expected = _dense_kpconv(conv, s_feats, q_points, s_points, nbr)
    with torch.no_grad():
        got = conv(s_feats, q_points, s_points, nbr)
        monkeypatch.setattr(kpn, "_CHUNK_ELEMENTS", 64)  # many tiny chunks
        got_chunked = conv(s_feats, q_points, s_points, nbr)
        kp.set_exact_arithmetic(conv, True)
        got_exact = conv(s_feats, q_points, s_points, nbr)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_exact, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_chunked, got, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got[7], conv.bias.detach())


def _exact_encode(golden_dir, reduced):
    _, enc, _ = reduced
    g, pyr, fast = _encode(golden_dir, reduced, "A")
    kp.set_exact_arithmetic(enc, True)
    try:
        with torch.no_grad():
            exact = enc(torch.ones(pyr.points[0].shape[0], 1), pyr)
    finally:
        kp.set_exact_arithmetic(enc, False)
    return g, pyr, fast, exact


def test_exact_backbone_matches_golden(golden_dir, reduced):
    """The official operation order (`set_exact_arithmetic`) against the official encoder output (pair A, all 5
    stages), within the same tolerance as the fast path, on any kernels; and fast vs exact: the same function up to
    float32 rounding."""
    g, pyr, fast, exact = _exact_encode(golden_dir, reduced)
    assert_close(exact[4].numpy(), g["enc_feats_s5"])
    for i in range(4):
        ref_rows, src_rows = stacked_head_rows(exact[i].numpy(), pyr.lengths[i])
        assert_close(ref_rows, g[f"enc_feats_s{i + 1}_ref_first32"])
        assert_close(src_rows, g[f"enc_feats_s{i + 1}_src_first32"])
        assert_close(fast[i].numpy(), exact[i].numpy())


@requires_golden_kernels
def test_exact_backbone_is_bit_identical_to_golden(golden_dir, reduced):
    """On the golden machine's kernels the official order reproduces the official encoder output bit for bit
    (opt-in, RDMNET_GOLDEN_BITWISE=1: on AVX2 ~85 % of the entries differ by an ulp or so)."""
    g, pyr, _, exact = _exact_encode(golden_dir, reduced)
    assert np.array_equal(exact[4].numpy(), g["enc_feats_s5"])
    for i in range(4):
        ref_rows, src_rows = stacked_head_rows(exact[i].numpy(), pyr.lengths[i])
        assert np.array_equal(ref_rows, g[f"enc_feats_s{i + 1}_ref_first32"])
        assert np.array_equal(src_rows, g[f"enc_feats_s{i + 1}_src_first32"])


def test_group_norm_fast_path_matches_torch():
    torch.manual_seed(4)
    gn = kp.GroupNorm(4, 16)
    torch.nn.init.normal_(gn.norm.weight)
    torch.nn.init.normal_(gn.norm.bias)
    x = torch.randn(500, 16) * 3 + 50  # large common offset: the two-pass variance must not cancel
    with torch.no_grad():
        fast = gn(x)
        gn.exact = True
        exact = gn(x)
    ref = torch.nn.functional.group_norm(x.double().T[None], 4, gn.norm.weight.double(), gn.norm.bias.double())
    assert fast.is_contiguous()
    torch.testing.assert_close(fast.double(), ref[0].T, rtol=0, atol=2e-5)
    torch.testing.assert_close(fast, exact, rtol=0, atol=2e-5)


def test_kpconv_backward_gives_gradients():
    torch.manual_seed(1)
    pts = torch.rand(50, 3)
    nbr = torch.randint(0, 51, (50, 12))
    conv = kp.KPConv(4, 6, 15, 0.5, 0.3)
    feats = torch.rand(50, 4, requires_grad=True)
    conv(feats, pts, pts, nbr).square().sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()
    assert conv.weights.grad.abs().sum() > 0
    grads = (feats.grad.clone(), conv.weights.grad.clone())
    feats.grad, conv.weights.grad = None, None
    kp.set_exact_arithmetic(conv, True)
    conv(feats, pts, pts, nbr).square().sum().backward()  # the official order: the same gradients
    torch.testing.assert_close(feats.grad, grads[0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(conv.weights.grad, grads[1], rtol=1e-5, atol=1e-6)


def test_kernel_disposition_and_init():
    base = kp.kernel_point_disposition(15)
    assert base.shape == (15, 3) and np.all(base[0] == 0)
    np.testing.assert_allclose(np.linalg.norm(base[1:], axis=1), 0.66, rtol=1e-6)
    d = np.linalg.norm(base[:, None] - base[None], axis=-1) + np.eye(15) * 9
    assert d.min() > 0.5  # well spread: no two kernel points closer than 0.76 * the shell radius
    torch.manual_seed(3)
    conv = kp.KPConv(1, 1, 15, 2.0, 1.0)
    r = conv.kernel_points.norm(dim=1)
    assert conv.kernel_points.shape == (15, 3) and r[0] == 0
    assert torch.all((r[1:] - 1.32).abs() < 0.1)  # scaled by the conv radius, small jitter only


def test_maxpool_inference_path_equals_bag_max():
    torch.manual_seed(5)
    x = torch.randn(200, 7)
    nbr = torch.randint(0, 201, (90, 13))  # 200 = padding
    nbr[0] = 200
    bag_max = torch.nn.functional.embedding_bag(nbr, torch.cat([x, torch.zeros(1, 7)]), mode="max")
    with torch.no_grad():
        assert torch.equal(kp.maxpool(x, nbr), bag_max)
    xg = x.clone().requires_grad_(True)
    out = kp.maxpool(xg, nbr)  # training path (bag-max with a backward)
    out.sum().backward()
    assert torch.equal(out.detach(), bag_max) and xg.grad.abs().sum() > 0


def test_maxpool_and_nearest_upsample_padding():
    x = torch.tensor([[-1.0, 2.0], [-3.0, -4.0]])
    nbr = torch.tensor([[0, 1], [1, 2]])  # 2 = padding (zero row)
    assert kp.maxpool(x, nbr).tolist() == [[-1.0, 2.0], [0.0, 0.0]]
    assert kp.nearest_upsample(x, torch.tensor([[1, 0], [2, 2]])).tolist() == [[-3.0, -4.0], [0.0, 0.0]]
