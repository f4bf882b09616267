"""Helpers for tests against the official-code golden outputs in ../shared/golden (see its golden_README.md).

Stable API (other test modules import it):
    PAIRS, COLLATE_NAMES
    golden_path(golden_dir, pair) -> Path
    load_golden(golden_dir, pair) -> dict[str, np.ndarray | str]     (cached per file; strings as str)
    collate_array(g, name) -> int64 array or None                   (None where only digests are stored)
    collate_digest(g, name) -> CollateDigest(sha256, shape, valid_counts, col0)
    sha256_int64(a) -> str
    assert_collate_matches(g, name, actual)                          (full array if stored, else digests)
    load_reduced_state_dict(golden_dir) -> dict[str, Tensor]
    sub_state_dict(state_dict, prefix) -> dict[str, Tensor]          (keys under `prefix.`, prefix stripped)
    load_reduced_config(golden_dir) -> dict                          (config_reduced.json `cfg`)
    stacked_head_rows(x, lengths, n=32) -> (ref_rows, src_rows)      (layout of the `*_first32` arrays)
"""
from __future__ import annotations

import functools
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np

# Pair id -> (src frame, ref frame). File names are golden_<src>_<ref>.npz.
PAIRS: Dict[str, Tuple[str, str]] = {
    "A": ("000000", "000004"),
    "B": ("000004", "000007"),
    "C": ("000000", "000007"),
}

COLLATE_NAMES = (
    [f"neighbors_s{i}" for i in range(1, 6)]
    + [f"subsampling_s{i}_to_s{i + 1}" for i in range(1, 5)]
    + [f"upsampling_s{i + 1}_to_s{i}" for i in range(1, 5)]
)

REDUCED_CHECKPOINT = "rdmnet_reduced_seed0.pth.tar"


def golden_path(golden_dir: Union[str, Path], pair: Union[str, Tuple[str, str]]) -> Path:
    """`pair` is "A"/"B"/"C", "<src>_<ref>" (e.g. "000000_000004") or a (src, ref) tuple."""
    if isinstance(pair, str) and pair in PAIRS:
        src, ref = PAIRS[pair]
    elif isinstance(pair, str):
        src, ref = pair.split("_")
    else:
        src, ref = pair
    return Path(golden_dir) / f"golden_{src}_{ref}.npz"


@functools.lru_cache(maxsize=4)
def _load_npz(path: str) -> Dict[str, object]:
    out: Dict[str, object] = {}
    with np.load(path) as z:
        for k in z.files:
            a = z[k]
            if a.dtype.kind == "U":
                out[k] = str(a)
            else:
                a.setflags(write=False)  # shared by the cache: callers must copy before editing
                out[k] = a
    return out


def load_golden(golden_dir: Union[str, Path], pair) -> Dict[str, object]:
    """All arrays of one golden pair file (read-only arrays; 0-d string entries returned as str)."""
    path = golden_path(golden_dir, pair)
    if not path.exists():
        raise FileNotFoundError(path)
    return dict(_load_npz(str(path)))


def sha256_int64(a) -> str:
    """SHA-256 of the array as C-contiguous little-endian int64 bytes (the golden digest convention)."""
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    return hashlib.sha256(np.ascontiguousarray(np.asarray(a), "<i8").tobytes()).hexdigest()


def collate_array(g: Dict[str, object], name: str) -> Optional[np.ndarray]:
    """Full collate index array as int64, or None when the file stores only its digests."""
    if name not in g:
        return None
    return np.asarray(g[name]).astype(np.int64)


@dataclass(frozen=True)
class CollateDigest:
    sha256: str
    shape: Tuple[int, int]
    valid_counts: Optional[np.ndarray]  # (rows,) int64 or None
    col0: Optional[np.ndarray]  # (rows,) int64 or None (upsampling arrays only)


def collate_digest(g: Dict[str, object], name: str) -> CollateDigest:
    vc = g.get(f"{name}_valid_counts")
    c0 = g.get(f"{name}_col0")
    return CollateDigest(
        sha256=str(g[f"{name}_sha256"]),
        shape=tuple(int(x) for x in np.asarray(g[f"{name}_shape"])),
        valid_counts=None if vc is None else np.asarray(vc).astype(np.int64),
        col0=None if c0 is None else np.asarray(c0).astype(np.int64),
    )


def assert_collate_matches(g: Dict[str, object], name: str, actual, sentinel: Optional[int] = None) -> None:
    """Exact check of a collate index array: element-wise when stored in full, otherwise shape, per-row valid
    counts / column 0 (for a readable failure) and the sha256 digest. `sentinel` = number of support points
    (inferred from the golden point arrays when None)."""
    if hasattr(actual, "detach"):
        actual = actual.detach().cpu().numpy()
    actual = np.asarray(actual).astype(np.int64)
    dig = collate_digest(g, name)
    assert tuple(actual.shape) == dig.shape, f"{name}: shape {actual.shape} != golden {dig.shape}"
    full = collate_array(g, name)
    if full is not None:
        bad = np.argwhere(actual != full)
        assert bad.size == 0, (
            f"{name}: {len(bad)} entries differ, first rows {np.unique(bad[:, 0])[:10].tolist()}"
        )
    else:
        if dig.valid_counts is not None:
            if sentinel is None:
                sentinel = _support_count(g, name)
            counts = (actual < sentinel).sum(1)
            bad = np.flatnonzero(counts != dig.valid_counts)
            assert bad.size == 0, f"{name}: valid counts differ in {bad.size} rows, first {bad[:10].tolist()}"
        if dig.col0 is not None:
            bad = np.flatnonzero(actual[:, 0] != dig.col0)
            assert bad.size == 0, f"{name}: column 0 differs in {bad.size} rows, first {bad[:10].tolist()}"
    assert sha256_int64(actual) == dig.sha256, f"{name}: sha256 differs from golden"


def _support_count(g: Dict[str, object], name: str) -> int:
    """Number of support points (= sentinel) of a collate array, from the golden stage point arrays."""
    if name.startswith("neighbors_s"):
        stage = int(name[len("neighbors_s"):])
    elif name.startswith("subsampling_s"):
        stage = int(name.split("_")[1][1:])  # supports = finer stage
    else:
        stage = int(name.split("_")[1][1:])  # upsampling_s(X+1)_to_sX: supports = coarser stage X+1
    return int(np.asarray(g[f"points_s{stage}"]).shape[0])


def stacked_head_rows(x, lengths, n: int = 32):
    """(first n ref rows, first n src rows) of a stacked [ref; src] array, as the golden `*_first32` arrays."""
    n_ref = int(lengths[0])
    return x[:n], x[n_ref:n_ref + n]


def load_reduced_state_dict(golden_dir: Union[str, Path]):
    import torch

    ckpt = torch.load(Path(golden_dir) / REDUCED_CHECKPOINT, map_location="cpu", weights_only=True)
    return ckpt["model"]


def sub_state_dict(state_dict, prefix: str):
    p = prefix.rstrip(".") + "."
    return {k[len(p):]: v for k, v in state_dict.items() if k.startswith(p)}


def load_reduced_config(golden_dir: Union[str, Path]) -> dict:
    with open(Path(golden_dir) / "config_reduced.json") as f:
        return json.load(f)["cfg"]


# ---------------------------------------------------------------------------------------------------- portability
# The golden files were computed on one machine. float32 results of the MKL / oneDNN / ATen kernels depend on the
# instruction set (AVX-512, AVX2, the portable "default" kernels), so the float stages are checked within
# tolerances measured across kernel settings (README "Tests"); only index / integer / point-gather outputs are
# exact. Bit-identity with the golden run (the `set_exact_arithmetic` feature) holds only on kernels that round
# like the golden machine's: those checks run only with RDMNET_GOLDEN_BITWISE=1.
import os  # noqa: E402

import pytest  # noqa: E402

GOLDEN_BITWISE = os.environ.get("RDMNET_GOLDEN_BITWISE") == "1"
requires_golden_kernels = pytest.mark.skipif(
    not GOLDEN_BITWISE,
    reason="bit-identity with the golden run needs the golden machine's float kernels (measured: not on AVX2 or "
           "ATEN_CPU_CAPABILITY=default); set RDMNET_GOLDEN_BITWISE=1 there")

# Pairs whose official inlier set is degenerate (A: 4 inliers sharing one source point, weighted covariance exactly
# 0; C: two distinct points, rank 1): their official rotation is float32 rounding noise of the SVD input, which no
# other kernel reproduces (measured here on AVX2: A 0.97 rad off, C 1.3e-4 rad / 3.6 mm). They are checked by what
# is well defined: the correspondences, and the official inliers mapped within 1 mm (determined_part_error).
DEGENERATE_PAIRS = ("A", "C")


def golden_inliers(g, radius: float = 0.6):
    """(ref, src) float64 fine correspondences that the official transform maps within ``radius``."""
    T = np.asarray(g["estimated_transform"], np.float64)
    ref, src = (np.asarray(g[k], np.float64) for k in ("fine_ref_corr_points", "fine_src_corr_points"))
    inl = np.linalg.norm(src @ T[:3, :3].T + T[:3, 3] - ref, axis=1) < radius
    return ref[inl], src[inl]


def determined_part_error(g, T, radius: float = 0.6):
    """(max distance between our and the official images of the official inliers' source points, whether all of
    them are inliers of T too, number of official inliers): what a degenerate inlier set does determine."""
    T_gold = np.asarray(g["estimated_transform"], np.float64)
    T = np.asarray(T, np.float64)
    ref, src = golden_inliers(g, radius)
    ours = src @ T[:3, :3].T + T[:3, 3]
    gold = src @ T_gold[:3, :3].T + T_gold[:3, 3]
    return float(np.abs(ours - gold).max()), bool((np.linalg.norm(ours - ref, axis=1) < radius).all()), len(src)
