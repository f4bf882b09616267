"""The :class:`~rdmnet_core.registration.rdmnet.Registrar`'s passes around one network pass: the symmetric (swapped)
order, the yaw / forward-shift hypotheses and the refinement passes from the answer."""
from __future__ import annotations

from dataclasses import replace
from typing import Dict, List, Tuple

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..geometry import inverse, make_transform
from ..types import Registration
from .base import moved

__all__ = ["PassesMixin"]


class PassesMixin:
    """The pass orchestration of :class:`~rdmnet_core.registration.rdmnet.Registrar` (it reads ``self.config`` and
    calls ``self._network_pass`` / ``self._cloud_pyramid``)."""

    def _orders(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                ref_pyr=None, src_pyr=None, ref_enc=None, src_enc=None) -> Tuple[Registration, Dict[str, torch.Tensor]]:
        """The given order, and with ``symmetric`` the swapped one too: the answer with the higher confidence.
        ``ref_pyr`` / ``src_pyr``: the clouds' own pyramids when already built (prepared clouds); each cloud's is
        built at most once, and both orders stack the same two. ``ref_enc`` / ``src_enc``: their encodings (a
        per-cloud encoder only; each cloud is then encoded at most once too, for both orders)."""
        from ..ops import stack_pyramids
        from ..ops.grid_subsample import map_clouds

        with timer("pyramid"):
            missing = [t for t, p in ((ref_t, ref_pyr), (src_t, src_pyr)) if p is None]
            # the two clouds side by side when torch may use 2 threads, as the stacked build does
            built = iter(map_clouds(self._cloud_pyramid, [(t,) for t in missing], sum(t.shape[0] for t in missing)))
            ref_pyr = next(built) if ref_pyr is None else ref_pyr
            src_pyr = next(built) if src_pyr is None else src_pyr
            pyramid = stack_pyramids(ref_pyr, src_pyr)
        encodings = None
        if self.model.per_cloud_encoder and min(int(n) for n in pyramid.lengths[-1]) >= self.config.inference.min_nodes:
            if ref_enc is None or src_enc is None:
                with timer("encoder"):
                    ref_enc = self.model.encode(ref_pyr) if ref_enc is None else ref_enc
                    src_enc = self.model.encode(src_pyr) if src_enc is None else src_enc
            encodings = (ref_enc, src_enc)
        direct, outputs = self._network_pass(ref_t, src_t, timer, list(notes), pyramid, encodings)
        if not (symmetric and outputs):  # no outputs: the network did not run (too few coarse nodes)
            return direct, outputs
        with timer("pyramid"):
            pyramid = stack_pyramids(src_pyr, ref_pyr)
        swapped, _ = self._network_pass(src_t, ref_t, timer, list(notes), pyramid,
                                        None if encodings is None else encodings[::-1])
        keep_swapped = swapped.success and (not direct.success or swapped.confidence > direct.confidence)
        result = _inverted(swapped) if keep_swapped else direct
        result.message = _joined(result.message, f"symmetric: {'swapped' if keep_swapped else 'given'} order kept "
                                 f"(confidence given {direct.confidence:.3f}, swapped {swapped.confidence:.3f})")
        return result, outputs

    def _hypotheses(self) -> List[Tuple[str, np.ndarray]]:
        """(label, A) of every hypothesis: the source is registered as A p (yaw turns, then forward shifts)."""
        inf = self.config.inference
        out = [(f"{yaw:+g} deg", make_transform(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), np.zeros(3)))
               for yaw in inf.yaw_hypotheses_deg]
        out += [(f"{dx:+g} m", make_transform(np.eye(3), np.array([dx, 0.0, 0.0]))) for dx in inf.shift_hypotheses_m]
        return out

    def _try_hypotheses(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                        best: Registration, ref_pyr=None, ref_enc=None) -> Registration:
        """The pair again from each of :meth:`_hypotheses`, run when the answer is failed or below the calibrated
        threshold. Yaw: the network was trained on pairs within +-45 deg of yaw (augmentation) and fails beyond (real
        seq 00 scans 72 -> 77, 57 deg: 37 deg off). Forward shift: on a self-similar road it can collapse to near-zero
        motion (simulated VLP-16 pair 110 -> 114: 8 m short; from a source 8 m ahead: 0.1 deg / 12 cm). The answer
        with the highest confidence wins, expressed in the untouched source frame."""
        tried = [f"given {best.confidence:.3f}"]
        for label, A in self._hypotheses():
            cand = self._orders_from(A, ref_t, src_t, timer, notes, symmetric, ref_pyr, ref_enc)
            tried.append(f"{label} {cand.confidence:.3f}")
            if cand.success and (not best.success or cand.confidence > best.confidence):
                best = replace(cand, message=_joined(cand.message, f"hypothesis {label} kept"))
        best.message = _joined(best.message, "hypotheses: " + ", ".join(tried))
        return best

    def _refine(self, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                first: Registration, ref_pyr=None, ref_enc=None) -> Registration:
        """One refinement pass: the source moved by the answer T and registered again (both orders with
        ``symmetric``); the new answer D composed as D T, its correspondences mapped back into the untouched source
        frame. Kept if it succeeds with at least the first answer's confidence. Why: the network registers a nearly
        aligned pair far more precisely than a 10 m one (its patches then hold the same surfaces); measured on the
        held-out real seq 00 9 m pairs (both directions): RRE 0.46 -> 0.28 deg, RTE 10.9 -> 8.4 cm; the pair
        76 -> 81 in the 57 deg turn from 2.4 to 0.38 deg."""
        cand = self._orders_from(np.asarray(first.transform, np.float64), ref_t, src_t, timer, notes, symmetric,
                                 ref_pyr, ref_enc)
        if not cand.success or cand.confidence < first.confidence:
            first.message = _joined(first.message, f"refinement pass not kept (confidence {cand.confidence:.3f})")
            return first
        return replace(cand, message=_joined(first.message, f"refined by a pass from the answer (confidence "
                                                            f"{first.confidence:.3f} -> {cand.confidence:.3f})"))

    def _orders_from(self, A: np.ndarray, ref_t: torch.Tensor, src_t: torch.Tensor, timer, notes, symmetric: bool,
                     ref_pyr=None, ref_enc=None) -> Registration:
        """:meth:`_orders` with the source registered as A p (a hypothesis, or the answer of a refinement pass), the
        answer expressed in the untouched source frame: D A, the correspondences mapped back by A^-1."""
        R = torch.as_tensor(A[:3, :3], dtype=src_t.dtype, device=src_t.device)
        t = torch.as_tensor(A[:3, 3], dtype=src_t.dtype, device=src_t.device)
        # the moved src: a new pyramid (and encoding); the ref's are reused
        cand, _ = self._orders(ref_t, src_t @ R.T + t, timer, notes, symmetric, ref_pyr, ref_enc=ref_enc)
        return replace(cand, transform=np.asarray(cand.transform, np.float64) @ A,
                       src_corr_points=moved(cand.src_corr_points, inverse(A)))


def _joined(*parts: str) -> str:
    return "; ".join(p for p in parts if p)


def _inverted(result: Registration) -> Registration:
    """A registration of (ref, src) read as one of (src, ref): the inverse transform, the correspondence pairs
    swapped; the quality features (fit, inliers) stay those the answer was judged by."""
    return replace(result, transform=inverse(np.asarray(result.transform, np.float64)),
                   ref_corr_points=result.src_corr_points, src_corr_points=result.ref_corr_points)
