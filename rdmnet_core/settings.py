"""The one configuration tree: every setting of the engine, the registrar, a replay and the ROS node.

Defaults are written once, in the dataclasses (:class:`~rdmnet_core.odometry.OdometryConfig`,
:class:`~rdmnet_core.registration.RegistrarConfig`, :class:`NodeConfig`). Everything else is a view of them:

- :class:`EngineSettings` (``odometry:``, ``registrar:``, ``replay:``) is what ``rdmnet replay --config`` reads and
  what a replay writes as ``config.yaml``; ``config/odometry.yaml`` is ``rdmnet config`` (its text is generated,
  comments included, from the dataclass sources).
- :class:`NodeSettings` is the ROS node's tree: the node's own fields at top level plus ``odometry.*`` and
  ``registrar.*``. Its ROS parameters are the flattened dotted names (:func:`flatten`), declared from the tree, so
  none can be missing or stale; ``config/rdmnet_ros.yaml`` is ``rdmnet config --node``.

Values are checked by type with the dotted key in the message (:mod:`rdmnet_core.config_io`); unknown keys are
errors. Old names of settings (``registrar`` for ``registrar.kind``, ``icp.*``, ``refine.*``, ``checkpoint``,
``device``, ``model_config`` at top level, ``base_to_lidar``) still load, with a deprecation warning naming the new
one (:data:`DEPRECATED_ALIASES`).
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import tokenize
import warnings
from dataclasses import dataclass, field
from io import StringIO
from pathlib import Path
from typing import Any, ClassVar, Dict, Iterable, List, Optional, Tuple, Type, TypeVar, Union

import yaml

from .config_io import ConfigError, ConfigTypeError, Range, check_ranges, from_dict, load_yaml, ranges_of
from .deskew import DeskewConfig
from .odometry import OdometryConfig
from .registration import RegistrarConfig

T = TypeVar("T")

# old dotted name (or prefix) -> the tree's name. Exact names first; a prefix alias maps "icp.x" -> "registrar.icp.x".
DEPRECATED_ALIASES: Dict[str, str] = {
    "registrar": "registrar.kind",  # only as a leaf: `registrar: icp` (a mapping under registrar is the tree's)
    "checkpoint": "registrar.checkpoint",
    "model_config": "registrar.model_config",
    "device": "registrar.device",
    "base_to_lidar": "odometry.extrinsic_base_lidar",
}
DEPRECATED_PREFIXES: Dict[str, str] = {"icp.": "registrar.icp.", "refine.": "registrar.refine."}


@dataclass
class NodeConfig:
    """Node-level parameters of ``rdmnet_node`` (ROS names = field names)."""

    input_topic: str = "/points"  # sensor_msgs/PointCloud2, sensor-data QoS (best effort)
    odom_frame: str = "odom"  # REP-105 parent of the published pose and of the TF
    base_frame: str = "base_link"  # REP-105 child: the robot body
    publish_tf: bool = True  # broadcast odom -> base_link on /tf (needs tf2_ros; logged when absent)
    invert_tf: bool = False  # broadcast base_link -> odom instead (when another node owns base_link's parent)
    queue_depth: int = 1  # scans waiting for inference; when full the oldest is dropped and counted
    path_max_poses: int = 10000  # rdmnet/path keeps the newest N poses
    # s between rdmnet/path messages (steady clock; only when the path changed). A 10000-pose Path costs ~75 ms to
    # build and serialize in Python, too much to repeat for every scan.
    path_period: float = 0.5
    diagnostics_period: float = 1.0  # s between /diagnostics messages (steady clock, also under use_sim_time)
    stale_timeout: float = 5.0  # s without a cloud before diagnostics report STALE
    # With use_sim_time: a /clock jump backwards (the bag is played again) resets the odometry, instead of every
    # following scan being skipped as "stamp_not_increasing".
    reset_on_time_jump: bool = True
    # numpy / scipy OpenBLAS threads of the node process (0: the library default, every core). The per-scan math is
    # small and OpenBLAS's idle workers spin: 144 -> 71 ms of CPU per scan with 1, the same wall time
    # (rdmnet_core/threads.py); that spinning core is the one the network's process and the driver need.
    blas_threads: int = 1

    # Allowed values (rdmnet_core.config_io; every one also finite).
    RANGES: ClassVar[Dict[str, Range]] = {
        "queue_depth": Range(ge=1),  # 0 would drop every scan
        "path_max_poses": Range(ge=1),
        "path_period": Range(gt=0),
        "diagnostics_period": Range(gt=0),
        "stale_timeout": Range(gt=0),
        "blas_threads": Range(ge=0),  # 0: the library default
    }

    def __post_init__(self) -> None:
        check_ranges(self)


def _live_odometry() -> OdometryConfig:
    # The two defaults where the node differs from a replay. Live, keyframe edges and recoveries run in a child
    # process holding its own copy of the network, at a lower priority, so tracking never waits for them (a replay
    # runs them in line: deterministic). Not on a thread of the node (`edge_mode: async`): small_gicp and parts of
    # numpy hold the interpreter lock, so a network thread stalls tracking (measured on the 2-core CPU: README,
    # "Live node at sensor rate"). And the deskew refinement (a second GICP per scan) is off, so that tracking keeps
    # the sensor rate on a CPU.
    return OdometryConfig(edge_mode="process", deskew=DeskewConfig(refine=False))


@dataclass
class NodeSettings(NodeConfig):
    """The ROS node's tree: :class:`NodeConfig` at top level, the engine and the registrar as groups."""

    odometry: OdometryConfig = field(default_factory=_live_odometry)
    registrar: RegistrarConfig = field(default_factory=RegistrarConfig)

    @property
    def node(self) -> NodeConfig:
        return NodeConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(NodeConfig)})


@dataclass
class ReplayRecord:
    """What a replay ran on (written to its ``config.yaml``; informational when that file is read back)."""

    source: str = ""
    topic: Optional[str] = None
    gt_topic: Optional[str] = None
    max_scans: Optional[int] = None

    # Checked when a file is loaded (from_dict), not here: a replay writes this record after it has started.
    RANGES: ClassVar[Dict[str, Range]] = {"max_scans": Range(ge=1)}  # None: every scan


@dataclass
class EngineSettings:
    """The tree of ``rdmnet replay --config`` and of a replay's ``config.yaml``."""

    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    registrar: RegistrarConfig = field(default_factory=RegistrarConfig)
    replay: ReplayRecord = field(default_factory=ReplayRecord)


# ------------------------------------------------------------------------------------------------ dotted names
def flatten_mapping(tree: Dict[str, Any], prefix: str = "") -> Dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1} (mappings only; lists and scalars are leaves)."""
    out: Dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(flatten_mapping(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def unflatten(values: Dict[str, Any]) -> Dict[str, Any]:
    """{"a.b": 1} -> {"a": {"b": 1}}, the shape :func:`rdmnet_core.config_io.from_dict` takes."""
    out: Dict[str, Any] = {}
    for key, value in values.items():
        node = out
        *parents, leaf = key.split(".")
        for i, p in enumerate(parents):
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigTypeError(f"config key {'.'.join(parents[:i + 1])!r} is a value and also a group "
                                      f"(because of {key!r})")
            node = child
        node[leaf] = value
    return out


def canonical_name(name: str) -> Optional[str]:
    """The tree's name for a deprecated one, or None when ``name`` is not deprecated."""
    if name in DEPRECATED_ALIASES:
        return DEPRECATED_ALIASES[name]
    for old, new in DEPRECATED_PREFIXES.items():
        if name.startswith(old):
            return new + name[len(old):]
    return None


def resolve_aliases(flat: Dict[str, Any], where: str = "") -> Dict[str, Any]:
    """Deprecated names in ``flat`` renamed to the tree's, with one DeprecationWarning each; both spellings of
    one setting at once is an error (which one would win is not obvious)."""
    out = {k: v for k, v in flat.items() if canonical_name(k) is None}
    for old, value in flat.items():
        new = canonical_name(old)
        if new is None:
            continue
        if new in out:
            raise ValueError(f"{where + ': ' if where else ''}{old!r} and {new!r} both set; {old!r} is the "
                             f"deprecated name of {new!r}: keep only {new!r}")
        warnings.warn(f"{where + ': ' if where else ''}config key {old!r} is deprecated; use {new!r}",
                      DeprecationWarning, stacklevel=3)
        out[new] = value
    return out


def settings_from_dict(cls: Type[T], data: Dict[str, Any], where: str = "") -> T:
    """Tree ``cls`` from a nested (YAML) or flat (dotted, ROS) mapping, deprecated names accepted."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigTypeError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    try:
        return from_dict(cls, unflatten(resolve_aliases(flatten_mapping(data), where)))
    except (TypeError, ValueError) as exc:  # keys in messages stay dotted tree names; the file is said once, first
        if not where:
            raise
        if isinstance(exc, ConfigError):  # keeps its class and its list of problems
            raise type(exc)(exc.problems, where=where) from exc
        raise ValueError(f"{where}: {exc}") from exc


def load_settings(path: Union[str, Path, None] = None, cls: Type[T] = EngineSettings) -> T:  # type: ignore[assignment]
    """Tree ``cls`` from a YAML file (default: the package's ``config/odometry.yaml``); missing keys keep their
    defaults. A replay's ``config.yaml`` is such a file: it loads back to the tree that ran."""
    from .resources import config_path

    p = config_path(str(path) if path else "odometry.yaml")
    return settings_from_dict(cls, load_yaml(p), where=str(p))


def load_engine_config(path: Union[str, Path, None] = None) -> Tuple[OdometryConfig, RegistrarConfig]:
    """(OdometryConfig, RegistrarConfig) of :func:`load_settings`."""
    s = load_settings(path, EngineSettings)
    return s.odometry, s.registrar


def _ros_leaf(name: str, value: Any) -> Any:
    if isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, (bool, int, float, str)) for v in value):
        kinds = {type(v) for v in value}
        if kinds <= {int, float}:
            return [float(v) for v in value] if float in kinds else list(value)
        if len(kinds) == 1:
            return list(value)
    # A leaf ROS cannot hold would be a setting the node silently cannot set: refuse at declaration time.
    raise TypeError(f"setting {name!r} = {value!r} cannot be a ROS parameter (give it a scalar or non-empty "
                    f"homogeneous list default)")


def flatten(obj: Any, prefix: str = "") -> Dict[str, Any]:
    """A tree instance as {"dotted.name": value}: its ROS parameters (tuples as lists)."""
    out: Dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, name + "."))
        else:
            out[name] = _ros_leaf(name, value)
    return out


def is_float_parameter(default: Any) -> bool:
    """Float (array) parameters are declared with dynamic typing, so that ``:=5`` or a YAML ``5`` (integers) are
    accepted by ROS; the tree's type check then turns them into floats and rejects anything else by name."""
    return isinstance(default, float) or (isinstance(default, list) and bool(default)
                                          and all(isinstance(v, float) for v in default))


def check_parameter_names(given: Iterable[str], known: Iterable[str], ignore: Iterable[str] = (),
                          ignore_prefixes: Iterable[str] = ()) -> List[str]:
    """The deprecated names among ``given``; raises ValueError for unknown ones, with the closest known names."""
    known = set(known)
    ignore, ignore_prefixes = set(ignore), tuple(ignore_prefixes)
    deprecated, unknown = [], []
    for name in sorted(set(given)):
        if name in known or name in ignore or name.startswith(ignore_prefixes):
            continue
        new = canonical_name(name)
        if new is not None and new in known:
            deprecated.append(name)
        else:
            unknown.append(name)
    if unknown:
        hints = []
        for name in unknown:
            close = sorted(k for k in known if k.endswith("." + name) or k.split(".")[-1] == name.split(".")[-1])
            if close:
                hints.append(f"{name} -> {close[0]}?")
        raise ValueError(f"unknown parameter(s) {unknown}" + (f" (did you mean: {', '.join(hints)})" if hints else ""))
    return deprecated


# ------------------------------------------------------------------------------------------------ YAML views
def _field_comments(cls: type) -> Dict[str, Tuple[List[str], str]]:
    """field -> (comment lines above it, trailing comment) from the class source: the YAML views carry the same
    words as the code, so they cannot go stale either. Empty when the source is not available."""
    out: Dict[str, Tuple[List[str], str]] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        lines = src.splitlines()
        comments: Dict[int, str] = {}
        for tok in tokenize.generate_tokens(StringIO(src).readline):
            if tok.type == tokenize.COMMENT:
                comments[tok.start[0]] = tok.string.lstrip("#").strip()
        body = ast.parse(src).body[0]
        for stmt in getattr(body, "body", []):
            if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                above, line = [], stmt.lineno - 1
                while line >= 1 and lines[line - 1].strip().startswith("#"):
                    above.insert(0, comments.get(line, ""))
                    line -= 1
                trailing = comments.get(stmt.end_lineno, "") if not lines[stmt.end_lineno - 1].strip().startswith("#") \
                    else ""
                out[stmt.target.id] = (above, trailing)
    return out


def _scalar(value: Any) -> str:
    # safe_dump writes floats the way ROS' YAML parser reads them (1.0e-05, not 1e-05).
    return yaml.safe_dump(value, default_flow_style=True, width=1_000_000).strip().removesuffix("...").strip()


def _emit(obj: Any, indent: int, lines: List[str], skip: Iterable[str] = ()) -> None:
    comments = _field_comments(type(obj))
    ranges = ranges_of(type(obj))
    pad = "  " * indent
    for f in dataclasses.fields(obj):
        if f.name in skip:
            continue
        value = getattr(obj, f.name)
        above, trailing = comments.get(f.name, ([], ""))
        if f.name in ranges:  # the file says what the loader accepts
            allowed = f"[range: {ranges[f.name].bounds or 'finite'}]"
            trailing = f"{trailing} {allowed}" if trailing else allowed
        lines.extend(f"{pad}# {c}".rstrip() for c in above)
        if dataclasses.is_dataclass(value):
            lines.append(f"{pad}{f.name}:" + (f"  # {trailing}" if trailing else ""))
            _emit(value, indent + 1, lines)
        else:
            plain = list(value) if isinstance(value, tuple) else value
            lines.append(f"{pad}{f.name}: {_scalar(plain)}" + (f"  # {trailing}" if trailing else ""))


def to_yaml(obj: Any, header: str = "", indent: int = 0, skip: Iterable[str] = ()) -> str:
    """YAML text of a tree instance, each key with the comments of its field in the source (top-level fields in
    ``skip`` left out)."""
    lines = [f"# {h}".rstrip() for h in header.splitlines()] if header else []
    _emit(obj, indent, lines, skip)
    return "\n".join(lines) + "\n"


ENGINE_HEADER = ("Engine and registrar defaults: `rdmnet config` prints this file, generated from the code's "
                 "dataclasses\n(edit those, then `rdmnet config --write`). `rdmnet replay --config FILE` reads these "
                 "sections; a\nreplay writes its effective tree as config.yaml (a valid --config). Unknown keys, "
                 "wrong types,\nnon-finite numbers and numbers outside their [range: ...]: errors, every one named.")
NODE_HEADER = ("Parameters of rdmnet_node, every one with its default: `rdmnet config --node` prints this file,\n"
               "generated from the code's dataclasses (`rdmnet config --write` rewrites it). Use:\n"
               "ros2 run rdmnet_ros rdmnet_node --ros-args --params-file config/rdmnet_ros.yaml\n"
               "Groups are dotted ROS names (odometry.keyframe_distance, registrar.icp.max_iterations, ...).\n"
               "Units: metres, radians unless a name says _deg, seconds (REP-103). Every number must be finite and\n"
               "within its [range: ...]; the node refuses to start otherwise, naming every bad parameter.")


def engine_yaml(settings: Optional[EngineSettings] = None) -> str:
    """``config/odometry.yaml``: the engine tree without its ``replay`` section (that describes one run)."""
    return to_yaml(settings or EngineSettings(), ENGINE_HEADER, skip=("replay",))


def node_yaml(settings: Optional[NodeSettings] = None, node_name: str = "rdmnet_node") -> str:
    """``config/rdmnet_ros.yaml``: the node tree under ``<node_name>: ros__parameters:``."""
    body = to_yaml(settings or NodeSettings(), indent=2)
    head = "\n".join(f"# {h}".rstrip() for h in NODE_HEADER.splitlines())
    return f"{head}\n{node_name}:\n  ros__parameters:\n{body}"


__all__ = ["NodeConfig", "NodeSettings", "EngineSettings", "ReplayRecord", "DEPRECATED_ALIASES",
           "settings_from_dict", "load_settings", "load_engine_config", "flatten", "unflatten", "flatten_mapping",
           "resolve_aliases",
           "canonical_name", "check_parameter_names", "is_float_parameter", "to_yaml", "engine_yaml", "node_yaml",
           "ConfigTypeError", "ConfigError"]
