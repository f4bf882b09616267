"""Loading RDMNet weights: official-format checkpoints, strict key/shape checks, architecture inference, and the
shipped default model.

Accepted files (both read with ``torch.load(weights_only=True)``, so a checkpoint can never run code):
  * the official format ``{'epoch', 'iteration', 'model': state_dict}`` (also training snapshots that add
    ``optimizer`` / ``scheduler``, which are ignored), optionally with a ``'config'`` dict (an ``RDMNetConfig`` as
    written by :func:`rdmnet_core.model.config.config_to_dict`) that fixes the architecture;
  * a bare state dict.

The architecture of a checkpoint comes, in this order, from: an explicit config, the checkpoint's own ``config``,
a side-car ``<name>.json`` / ``<name>.yaml`` next to it, or the tensor shapes (:func:`infer_config_from_state_dict`:
widths and depths from the shapes, every other value from the official KITTI config).
"""
from __future__ import annotations

import json
import pickle
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple, Union

import torch

from . import config_io
from .model.config import RDMNetConfig, config_from_dict, official_kitti_config
from .resources import weights_dir

__all__ = [
    "CheckpointError", "CheckpointMismatchError", "CheckpointFile", "StateDictReport", "DEFAULT_CHECKPOINT_NAME",
    "load_checkpoint_object", "read_checkpoint", "check_finite", "compare_state_dict", "expected_state_dict_shapes", "infer_config_from_state_dict",
    "load_checkpoint", "load_model", "default_checkpoint_path",
]

DEFAULT_CHECKPOINT_NAME = "rdmnet_default.pth"
_REPORT_LIST_LIMIT = 20


class CheckpointError(RuntimeError):
    """The file cannot be used as RDMNet weights (missing, not a weights file, no state dict)."""


class CheckpointMismatchError(CheckpointError):
    """The state dict does not fit the architecture; ``report`` lists every difference."""

    def __init__(self, message: str, report: "StateDictReport") -> None:
        super().__init__(message)
        self.report = report


@dataclass
class CheckpointFile:
    path: Path
    state_dict: Dict[str, torch.Tensor]
    config: Optional[Dict[str, Any]] = None  # architecture stored with the weights, if any
    meta: Dict[str, Any] = field(default_factory=dict)  # epoch / iteration of official checkpoints


@dataclass
class StateDictReport:
    """Key-by-key comparison of a state dict with what a model expects."""

    missing: List[str] = field(default_factory=list)  # expected by the model, absent from the checkpoint
    unexpected: List[str] = field(default_factory=list)  # in the checkpoint, unknown to the model
    mismatched: List[Tuple[str, Tuple[int, ...], Tuple[int, ...]]] = field(default_factory=list)  # key, ckpt, model
    num_matched: int = 0

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        if self.ok:
            return f"state dict matches: {self.num_matched} keys, all shapes equal"
        lines = [f"{self.num_matched} keys match; {len(self.missing)} missing, {len(self.unexpected)} unexpected, "
                 f"{len(self.mismatched)} with a different shape"]

        def listing(title: str, items: List[str]) -> None:
            if not items:
                return
            lines.append(f"  {title} ({len(items)}):")
            lines.extend(f"    {x}" for x in items[:_REPORT_LIST_LIMIT])
            if len(items) > _REPORT_LIST_LIMIT:
                lines.append(f"    ... and {len(items) - _REPORT_LIST_LIMIT} more")

        listing("missing from the checkpoint", self.missing)
        listing("unexpected in the checkpoint", self.unexpected)
        listing("shape mismatches (checkpoint vs model)",
                [f"{k}: {tuple(a)} vs {tuple(b)}" for k, a, b in self.mismatched])
        return "\n".join(lines)


def _last_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and "torch.load" not in ln]
    return re.sub(r"\x1b\[[0-9;]*m", "", lines[-1] if lines else type(exc).__name__)[:200]


def _shape(v: Any) -> Tuple[int, ...]:
    return tuple(int(x) for x in (v.shape if hasattr(v, "shape") else v))


def compare_state_dict(expected: Mapping[str, Any], actual: Mapping[str, Any]) -> StateDictReport:
    """Compare two mappings key -> tensor (or key -> shape). Order of keys is irrelevant."""
    report = StateDictReport()
    for key, value in expected.items():
        if key not in actual:
            report.missing.append(key)
        elif _shape(actual[key]) != _shape(value):
            report.mismatched.append((key, _shape(actual[key]), _shape(value)))
        else:
            report.num_matched += 1
    report.unexpected = [k for k in actual if k not in expected]
    return report


def load_checkpoint_object(path: Union[str, Path]) -> Mapping[str, Any]:
    """The top-level dict of a checkpoint file, loaded with ``weights_only=True``; :class:`CheckpointError` with the
    reason and the fix for a missing, corrupt, pickled-code or non-dict file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if found is None:  # not a pickle at all (truncated download, wrong file)
            raise CheckpointError(f"{path} cannot be read as a torch checkpoint (corrupt or not a checkpoint: "
                                  f"{_last_line(exc)})") from exc
        raise CheckpointError(
            f"{path} is not a plain weights file: it holds a pickled Python object ({found.group(1)}) that a "
            f"weights-only load refuses to run. Re-save the weights alone, e.g. "
            f"torch.save({{'model': model.state_dict()}}, path), from code you trust.") from exc
    except Exception as exc:  # noqa: BLE001 - zip/format errors of torch.load have many types
        raise CheckpointError(f"{path} cannot be read as a torch checkpoint: {type(exc).__name__}: "
                              f"{_last_line(exc)}") from exc
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict ({{'model': state_dict}} or a state dict), "
                              f"got {type(obj).__name__}")
    return obj


def read_checkpoint(path: Union[str, Path]) -> CheckpointFile:
    """Read a checkpoint safely; raises :class:`CheckpointError` with the reason and the fix."""
    path = Path(path)
    obj = load_checkpoint_object(path)
    config = None
    meta: Dict[str, Any] = {}
    if "model" in obj and isinstance(obj["model"], Mapping):
        state_dict = obj["model"]
        config = obj.get("config") if isinstance(obj.get("config"), Mapping) else None
        meta = {k: obj[k] for k in ("epoch", "iteration", "provenance", "calibration") if k in obj}
    else:
        state_dict = obj
    non_tensors = [k for k, v in state_dict.items() if not isinstance(v, torch.Tensor)]
    if not state_dict or non_tensors:
        raise CheckpointError(f"{path}: no state dict found (entries that are not tensors: {non_tensors[:5]}); "
                              f"expected {{'model': state_dict}} or a bare state dict")
    # Weights saved from a DistributedDataParallel wrapper carry a 'module.' prefix on every key.
    if all(k.startswith("module.") for k in state_dict):
        state_dict = {k[len("module."):]: v for k, v in state_dict.items()}
    check_finite(state_dict, path)
    return CheckpointFile(path=path, state_dict=dict(state_dict), config=dict(config) if config else None, meta=meta)


def check_finite(state_dict: Mapping[str, torch.Tensor], where: Union[str, Path] = "state dict") -> None:
    """:class:`CheckpointError` naming every key (up to 20) whose tensor holds NaN or Inf: such weights would load
    and then turn every registration into NaN (the node would degrade every scan, forever)."""
    bad = []
    for key, v in state_dict.items():
        if torch.is_floating_point(v) or torch.is_complex(v):
            finite = torch.isfinite(v)
            if not bool(finite.all()):
                n_nan = int(torch.isnan(v).sum())
                bad.append(f"{key} ({n_nan} NaN, {int((~finite).sum()) - n_nan} Inf of {v.numel()})")
    if bad:
        more = f" ... and {len(bad) - _REPORT_LIST_LIMIT} more" if len(bad) > _REPORT_LIST_LIMIT else ""
        raise CheckpointError(f"{where}: {len(bad)} weight tensor(s) hold non-finite values (NaN/Inf): "
                              f"{', '.join(bad[:_REPORT_LIST_LIMIT])}{more}. The file is damaged or comes from a "
                              f"diverged training run; use an earlier checkpoint.")


def expected_state_dict_shapes(cfg: RDMNetConfig) -> Dict[str, Tuple[int, ...]]:
    """Key -> shape of the state dict of ``RDMNet(cfg)``, in the model's order (built on the meta device where the
    initialisers allow it: no memory, no initialisation cost)."""
    from .model.rdmnet import RDMNet

    try:
        with torch.device("meta"):
            model = RDMNet(cfg.model)
    except Exception:  # noqa: BLE001 - an initialiser that needs real values (e.g. .item()): build on the CPU
        model = RDMNet(cfg.model)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def _need(sd: Mapping[str, torch.Tensor], key: str, ndim: Optional[int] = None, layout: str = "") -> torch.Tensor:
    if key not in sd:
        raise CheckpointError(f"cannot infer the RDMNet architecture: key {key!r} is missing (is this an RDMNet "
                              f"checkpoint? its first keys are {list(sd)[:5]})")
    if ndim is not None and sd[key].dim() != ndim:
        raise CheckpointError(f"cannot infer the RDMNet architecture: key {key!r} has shape {tuple(sd[key].shape)}, "
                              f"expected {ndim} dimensions{' ' + layout if layout else ''}")
    return sd[key]


def _count_layers(sd: Mapping[str, torch.Tensor], prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"\.transformer\.layers\.(\d+)\.")
    ids = {int(m.group(1)) for k in sd for m in [pattern.match(k)] if m}
    if not ids or len(ids) % 2:
        raise CheckpointError(f"cannot infer the RDMNet architecture: {prefix} has layers {sorted(ids)}, "
                              f"expected (self, cross) pairs")
    return len(ids) // 2


def infer_config_from_state_dict(state_dict: Mapping[str, torch.Tensor],
                                 base: Optional[RDMNetConfig] = None) -> RDMNetConfig:
    """Architecture widths and depths read from tensor shapes; every other value from ``base`` (default: the
    official KITTI config).

    Two values are not visible in any shape and follow conventions that hold for both the official and the golden
    reduced model: ``num_heads`` is taken from ``base`` (4), and ``group_norm`` = min(base.group_norm, init_dim/2)
    (32 for init_dim 64, 8 for init_dim 16). A checkpoint that breaks them must carry its config.
    """
    base = base or official_kitti_config()
    sd = state_dict
    kp = _need(sd, "encoder.encoder1_1.KPConv.weights", 3, "(kernel_size, input_dim, init_dim)")
    kernel_size, input_dim, init_dim = (int(x) for x in kp.shape)
    output_dim = int(_need(sd, "decoder.decoder2.mlp.weight", 2, "(output_dim + 1, input)").shape[0]) - 1
    in_proj = _need(sd, "transformer.in_proj.weight", 2, "(hidden, input)")
    out_proj = _need(sd, "transformer.out_proj.weight", 2, "(output, hidden)")
    in_proj2 = _need(sd, "transformer2.in_proj.weight", 2, "(hidden, input)")
    mlps, i = [], 0
    while f"vote.mlp_modules.{i}.weight" in sd and sd[f"vote.mlp_modules.{i}.weight"].dim() == 2:
        mlps.append(int(sd[f"vote.mlp_modules.{i}.weight"].shape[0]))
        i += 3  # Linear, LayerNorm, ReLU per vote MLP layer
    if not mlps:
        raise CheckpointError("cannot infer the RDMNet architecture: no vote.mlp_modules.* weights")
    b = replace(base.model.backbone, kernel_size=kernel_size, input_dim=input_dim, init_dim=init_dim,
                output_dim=output_dim, group_norm=min(base.model.backbone.group_norm, max(init_dim // 2, 1)))
    r = replace(base.model.roformer, input_dim=int(in_proj.shape[1]), hidden_dim=int(in_proj.shape[0]),
                output_dim=int(out_proj.shape[0]), input_dim2=int(in_proj2.shape[1]),
                num_layers=_count_layers(sd, "transformer"), num_layers2=_count_layers(sd, "transformer2"))
    v = replace(base.model.vote, mlps=tuple(mlps))
    cfg = replace(base, model=replace(base.model, backbone=b, roformer=r, vote=v))
    try:
        return cfg.validate()
    except ValueError as exc:
        raise CheckpointError(f"the widths read from the checkpoint do not form a valid RDMNet: {exc}") from exc


def _sidecar_config(path: Path) -> Optional[Dict[str, Any]]:
    name = path.name
    for suffix in (".pth.tar", ".pth", ".pt", ".tar"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
            break
    for ext in (".json", ".yaml", ".yml"):
        p = path.with_name(name + ext)
        if p.is_file():
            if ext == ".json":
                with open(p, encoding="utf-8") as fh:
                    return json.load(fh)
            return config_io.load_yaml(p)
    return None


def resolve_config(ckpt: CheckpointFile, config: Union[None, str, Path, RDMNetConfig] = None) -> RDMNetConfig:
    """The architecture to build for ``ckpt`` (see the module docstring for the order)."""
    if isinstance(config, RDMNetConfig):
        return config.validate()
    if config is not None:
        from .model.config import load_rdmnet_config

        return load_rdmnet_config(config)
    if ckpt.config is not None:
        return config_from_dict(ckpt.config, where=f"{ckpt.path}['config']")
    side = _sidecar_config(ckpt.path)
    if side is not None:
        return config_from_dict(side, where=f"side-car config of {ckpt.path}")
    return infer_config_from_state_dict(ckpt.state_dict)


def load_checkpoint(path: Union[str, Path], model: Optional[torch.nn.Module] = None,
                    config: Union[None, str, Path, RDMNetConfig] = None
                    ) -> Tuple[Dict[str, torch.Tensor], StateDictReport]:
    """Read ``path`` and check it key by key and shape by shape against ``model`` (or, without a model, against the
    architecture of ``config`` / the checkpoint). Returns ``(state_dict, report)``; never loads on mismatch."""
    ckpt = read_checkpoint(path)
    expected = model.state_dict() if model is not None else expected_state_dict_shapes(resolve_config(ckpt, config))
    return ckpt.state_dict, compare_state_dict(expected, ckpt.state_dict)


def load_model(path: Union[str, Path], config: Union[None, str, Path, RDMNetConfig] = None,
               device: Union[str, torch.device] = "cpu"):
    """Build RDMNet for the checkpoint and load it strictly. Returns ``(model in eval mode, RDMNetConfig, meta)``.

    Raises :class:`CheckpointMismatchError` (with the full report) when the weights do not fit the architecture.
    """
    from .model.rdmnet import RDMNet

    ckpt = read_checkpoint(path)
    cfg = resolve_config(ckpt, config)
    model = RDMNet(cfg.model)
    report = compare_state_dict(model.state_dict(), ckpt.state_dict)
    if not report.ok:
        raise CheckpointMismatchError(
            f"checkpoint {ckpt.path} does not fit the RDMNet architecture "
            f"(init_dim {cfg.model.backbone.init_dim}, roformer hidden {cfg.model.roformer.hidden_dim}):\n{report}",
            report)
    model.load_state_dict(ckpt.state_dict, strict=True)
    model.to(device).eval()
    return model, cfg, ckpt.meta


def default_checkpoint_path() -> Path:
    """The shipped default model, ``rdmnet_core/weights/rdmnet_default.pth``; a clear error when it is absent."""
    d = weights_dir()
    p = d / DEFAULT_CHECKPOINT_NAME
    if not p.is_file():
        where = f"{d} does not exist" if not d.is_dir() else f"{d} has no {DEFAULT_CHECKPOINT_NAME}"
        raise CheckpointError(
            f"no shipped default RDMNet model: {where}. Pass a checkpoint explicitly, e.g. "
            f"Registrar.from_checkpoint('path/to/rdmnet.pth.tar') (the official KITTI weights load unchanged), "
            f"or train one with `rdmnet train`.")
    return p
