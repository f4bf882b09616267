"""Provenance of a benchmark result: what produced the figures, where and when.

Every benchmark command that writes a JSON result puts :func:`provenance` under the key ``"provenance"`` (see
:func:`with_provenance`), so a figure in the README can be traced to the command line, the package version and
commit, the machine and the date that produced it.
"""
from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

_REPO = Path(__file__).resolve().parents[1]
_COMMAND: Optional[List[str]] = None  # the ``rdmnet ...`` command line being run (set by rdmnet_core.cli.main)


def set_command(argv: Optional[List[str]]) -> None:
    """Record the command line that :func:`provenance` reports (``rdmnet`` calls it with its own arguments, so a
    command run in-process, e.g. from a test, names itself and not the host program)."""
    global _COMMAND
    _COMMAND = None if argv is None else list(argv)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def git_commit(repo: Path = _REPO) -> Optional[str]:
    """Commit of the checkout the package runs from (with ``-dirty`` when it has uncommitted changes); None
    outside a git checkout (an installed wheel)."""
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def distribution_version(name: str) -> Optional[str]:
    """Installed version of the distribution ``name``; None when it is not installed (or a source checkout on
    PYTHONPATH)."""
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001 - not installed
        return None


def package_version() -> Optional[str]:
    return distribution_version("rdmnet_ros")


def _load_avg() -> Optional[float]:
    """1-minute load average when the result was taken: other work on the machine slows wall-clock figures."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _device_info(device: Optional[str]) -> Dict[str, Any]:
    if device in (None, "", "auto"):  # what ``--device auto`` picks
        try:
            import torch

            device = "cuda" if torch.cuda.is_available() else "cpu"
        except ImportError:
            device = "cpu"
    out: Dict[str, Any] = {"device": device}
    if device and device.startswith("cuda"):
        try:
            import torch

            idx = torch.device(device).index or 0
            out["gpu"] = torch.cuda.get_device_name(idx)
            out["cuda"] = torch.version.cuda
        except Exception as exc:  # noqa: BLE001 - report, do not fail a benchmark over its label
            out["gpu"] = f"unknown ({exc})"
    return out


SHARED_VAR = "$RDMNET_SHARED"  # how a command names the shared data folder (rdmnet_core.resources.SHARED_ENV)


def _shared_root(argv: Sequence[str]) -> Optional[Path]:
    """The shared data folder of this run: its ``--shared DIR`` option, else ``$RDMNET_SHARED``; None when
    neither is given (a path into it then stays as written, nothing is guessed)."""
    for i, arg in enumerate(argv):
        if arg == "--shared" and i + 1 < len(argv):
            return Path(argv[i + 1]).resolve()
        if arg.startswith("--shared="):
            return Path(arg.split("=", 1)[1]).resolve()
    env = os.environ.get(SHARED_VAR[1:])
    return Path(env).resolve() if env else None


def _portable_path(text: str, roots: Sequence[Tuple[Path, str]]) -> str:
    """``text`` relative to the first root it lies under (written as that root's prefix), else unchanged."""
    if not text.startswith("/"):
        return text
    path = Path(os.path.normpath(text))
    for root, prefix in roots:
        try:
            rel = path.relative_to(root).as_posix()
        except ValueError:
            continue
        return (prefix + "/" + rel if rel != "." else prefix) if prefix else (rel if rel != "." else ".")
    return text


def portable_command(argv: Sequence[str], repo: Path = _REPO, cwd: Optional[Path] = None) -> str:
    """The command line as it can be rerun from a checkout on another machine: absolute paths into the shared
    data folder become ``$RDMNET_SHARED/...``, those into the repository or the working directory become relative
    to it, also inside ``NAME=PATH`` arguments (``--set k08=/abs/sim/k08``). A script of the repository is named
    as ``python tools/x.py``; an installed entry point (``.venv/bin/rdmnet``) by its name. Paths elsewhere (a
    scratch folder the user chose) are kept as given: they are the user's, not this machine's layout."""
    if not argv:
        return ""
    cwd = (cwd or Path.cwd()).resolve()
    shared = _shared_root(argv)
    # The most specific root first: the shared folder may sit inside the checkout or the working directory.
    roots = sorted([(r, p) for r, p in ((shared, SHARED_VAR), (repo.resolve(), ""), (cwd, "")) if r is not None],
                   key=lambda rp: len(rp[0].parts), reverse=True)
    head = argv[0]
    script = Path(head) if os.path.isabs(head) else cwd / head
    if head.endswith(".py") and script.is_file():
        rel = _portable_path(str(script.resolve()), roots)
        first = ["python", rel if not rel.startswith("/") else os.path.basename(head)]
    else:
        first = [os.path.basename(head)]
    out = []
    for arg in argv[1:]:
        out.append("=".join(_portable_path(part, roots) for part in arg.split("=")))
    return " ".join(first + out)


def provenance(argv: Optional[List[str]] = None, device: Optional[str] = None,
               threads: Optional[int] = None, **extra: Any) -> Dict[str, Any]:
    """The provenance block: command line, package version and commit, machine (CPU model, cores, torch threads,
    device), Python / torch versions, UTC date. ``extra`` keys are added as given."""
    torch_threads = threads
    # From the installed metadata: the results may come from worker processes, this one need not import torch.
    torch_version = distribution_version("torch")
    if "torch" in sys.modules or threads is None:
        try:
            import torch

            torch_version = torch.__version__
            if torch_threads is None:
                torch_threads = torch.get_num_threads()
        except ImportError:
            pass
    cmd = list(argv if argv is not None else _COMMAND if _COMMAND is not None else sys.argv)
    block = {
        "command": portable_command(cmd),
        "package_version": package_version(),
        "git_commit": git_commit(),
        "date_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
        "machine": {"cpu_model": cpu_model(), "cores": os.cpu_count(), "arch": platform.machine(),
                    "torch_threads": torch_threads, "load_avg_1m": _load_avg(), **_device_info(device)},
        "python": platform.python_version(),
        "torch": torch_version,
    }
    block.update(extra)
    return block


def with_provenance(result: Any, prov: Optional[Dict[str, Any]] = None, **kwargs: Any) -> Dict[str, Any]:
    """``{"provenance": ..., **result}`` for a dict result, ``{"provenance": ..., "rows": result}`` for a list.
    ``prov``: a block taken when the run started (the commit and date of the code that ran); else one made now."""
    prov = prov if prov is not None else provenance(**kwargs)
    if isinstance(result, dict):
        return {"provenance": prov, **result}
    return {"provenance": prov, "rows": result}


def result_rows(data: Any) -> List[Dict[str, Any]]:
    """The rows of a result file written with or without :func:`with_provenance` (older files are bare lists)."""
    if isinstance(data, list):
        return data
    return list(data.get("rows", []))


__all__ = ["cpu_model", "distribution_version", "git_commit", "package_version", "portable_command", "provenance",
           "result_rows", "set_command",
           "with_provenance"]
