"""Where files live: the package's own (YAML configs, the shipped default model) and the project's shared data.

Configs are ROS-style ``share/rdmnet_ros/config`` data files. They are found, in order, in the ament index (colcon
workspace / full ROS install), in ``<sys.prefix>/share/rdmnet_ros`` (pip install into a venv) and in the source
checkout (editable install, tests).

The shared data folder (real KITTI frames, GT pose files, golden outputs; read-only, never in the package) is only
ever located explicitly: a ``--shared DIR`` option or the ``RDMNET_SHARED`` variable (:func:`shared_dir`). It is
never derived from where the package is installed (an installed package would point into site-packages).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import List

PACKAGE = "rdmnet_ros"
_SOURCE_ROOT = Path(__file__).resolve().parents[1]


def share_dirs() -> List[Path]:
    dirs: List[Path] = []
    try:  # optional: only on a ROS install
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory(PACKAGE)))
    except Exception:  # noqa: BLE001 - not a ROS install, or package not in the index
        pass
    dirs.append(Path(sys.prefix) / "share" / PACKAGE)
    dirs.append(_SOURCE_ROOT)
    return dirs


def config_path(name: str) -> Path:
    """Absolute path of ``config/<name>``; raises FileNotFoundError listing the places searched."""
    if os.path.isabs(name) or os.path.exists(name):
        return Path(name)
    searched = []
    for d in share_dirs():
        p = d / "config" / name
        searched.append(str(p))
        if p.is_file():
            return p
    raise FileNotFoundError(f"config {name!r} not found; searched: {searched}")


def weights_dir() -> Path:
    """Folder of the shipped model weights (package data of rdmnet_core)."""
    return Path(__file__).resolve().parent / "weights"


SHARED_ENV = "RDMNET_SHARED"


class SharedDataError(FileNotFoundError):
    """The shared data folder (or a data set in it) is not where the user said, or nobody said where it is."""


def shared_dir(explicit: "str | os.PathLike[str] | None" = None) -> Path:
    """The shared data folder: ``explicit`` (a ``--shared`` option), else ``$RDMNET_SHARED``; a clear
    :class:`SharedDataError` when neither is given or the folder does not exist."""
    given, origin = (explicit, "--shared") if explicit else (os.environ.get(SHARED_ENV), SHARED_ENV)
    if not given:
        raise SharedDataError(f"the shared data folder is not set: pass --shared DIR or set {SHARED_ENV}=DIR "
                              f"(the folder holding data/, e.g. data/kitti_09_frames_0010-0014)")
    path = Path(given).expanduser()
    if not path.is_dir():
        raise SharedDataError(f"shared data folder {path} (from {origin}) does not exist")
    return path


def shared_data(name: str, explicit: "str | os.PathLike[str] | None" = None) -> Path:
    """``<shared>/data/<name>``, which must exist (see :func:`shared_dir`)."""
    root = shared_dir(explicit)
    path = root / "data" / name
    if not path.exists():
        raise SharedDataError(f"{path} not found in the shared data folder {root}")
    return path


def add_shared_argument(parser) -> None:
    """The ``--shared DIR`` option of every command that reads the shared data."""
    parser.add_argument("--shared", metavar="DIR", default=None,
                        help=f"the shared data folder (holding data/); default ${SHARED_ENV}")


# ------------------------------------------------------------------------------------------------ measurement
def _status_mb(key: str) -> float:
    """A memory line of /proc/self/status in MB (Linux); elsewhere the peak from ``resource`` (rough)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB; macOS: bytes (rough)


def peak_rss_mb() -> float:
    """Peak resident memory of this process since it was exec'd (MB): the one memory figure of the benchmarks.

    Linux ``VmHWM`` and not ``ru_maxrss``: the latter survives fork + exec, so a worker started from a 300 MB
    parent would report at least 300 MB whatever it used itself.
    """
    return _status_mb("VmHWM")


def rss_mib() -> float:
    """Current resident memory of this process (MiB, ``VmRSS``): the growth measure of the soak tests, where the
    peak (:func:`peak_rss_mb`) would hide memory given back."""
    return _status_mb("VmRSS")


class WorkerError(RuntimeError):
    """A measurement subprocess failed; ``detail``: its last error line, ``stderr_tail``: the end of its stderr."""

    def __init__(self, message: str, detail: str = "", stderr_tail: str = "") -> None:
        super().__init__(message)
        self.detail = detail
        self.stderr_tail = stderr_tail


def run_worker(module: str, spec: dict, label: str = "") -> dict:
    """Run ``python -m <module> '<spec json>'`` in a fresh interpreter and return the JSON object it prints last.

    The one subprocess runner of the benchmarks: a fresh process per measurement, so that its peak memory is its
    own and a crash costs one measurement. The child imports this very package (its root goes first on PYTHONPATH:
    code location, not data). Raises :class:`WorkerError` when it fails or prints no result.
    """
    import json
    import subprocess

    env = dict(os.environ)
    env["PYTHONPATH"] = str(_SOURCE_ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-m", module, json.dumps(spec)], capture_output=True, text=True, env=env)
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        last = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}, no output"])[-1]
        raise WorkerError(f"{label or module} failed: {last}", last, proc.stderr[-3000:])
    return json.loads(lines[-1])
