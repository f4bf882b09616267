"""Shared fixtures: the real recordings in ../shared/data (read-only; never copied into the repo)."""
import importlib
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RDMNET_SHARED", REPO.parent / "shared")).resolve()
# The library and the CLI never guess where the shared data is (--shared / RDMNET_SHARED only); the tests know it
# from the checkout layout (CI: $d/main beside $d/shared) and say so to every command and subprocess they run.
if SHARED.is_dir():
    os.environ.setdefault("RDMNET_SHARED", str(SHARED))
# Device of the golden end-to-end network checks: cpu unless RDMNET_TEST_DEVICE says otherwise (tools/gpu_check.sh
# sets cuda). A requested device that is absent fails the run: it is never silently replaced by the CPU.
TEST_DEVICE = os.environ.get("RDMNET_TEST_DEVICE", "cpu")


# Modules the tested install ('.[ros,test]', setup.py's extras) provides, with the extra that brings each. Under CI
# a missing one is a broken install and fails; run by hand without that extra, its tests skip. Optional modules
# the install does not provide (launch, launch_ros, tf2_ros: a full ROS install only) keep pytest.importorskip.
INSTALLED_MODULES = {"rclpy": "ros", "ray": "test", "kiss_icp": "test", "genz_icp": "test", "evo": "test",
                     "pyarrow": "test"}


def require_module(name: str) -> ModuleType:
    """``pytest.importorskip`` for a module the install provides: a failure under CI, a skip otherwise. Usable at
    module level (a failure there is a collection error, never a silently skipped file)."""
    extra = INSTALLED_MODULES.get(name)
    if extra is None:
        raise ValueError(f"{name!r} is not provided by the install: use pytest.importorskip for optional modules")
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        error = exc  # reported below, outside the handler: one clear line, not a chained traceback
    if os.environ.get("CI"):
        pytest.fail(f"{name} is missing, but the '.[{extra}]' install provides it: {error!r}", pytrace=False)
    pytest.skip(f"{name} not installed (pip install '.[{extra}]')", allow_module_level=True)


def _require(path: Path) -> Path:
    if not path.exists():
        # In CI the data must be there: a missing folder is a failure, not a skip.
        if os.environ.get("CI"):
            pytest.fail(f"required shared data missing: {path}")
        pytest.skip(f"shared data not available: {path}")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return _require(SHARED / "data")


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    return _require(SHARED / "golden")


@pytest.fixture(scope="session")
def kitti09(shared_data) -> Path:
    return _require(shared_data / "kitti_09_frames_0010-0014")


@pytest.fixture(scope="session")
def kitti00(shared_data, tmp_path_factory):
    """``kitti00(first=0, count=0)``: the real KITTI seq 00 scans of the shared data written as a KITTI folder
    (its expand.py; count 0 = all), once per stretch and session, under a temporary folder."""
    folder = _require(shared_data / "kitti00_keyframes_000-099")
    made = {}

    def expand(first: int = 0, count: int = 0) -> Path:
        if (first, count) not in made:
            dest = tmp_path_factory.mktemp(f"kitti00_{first}_{count}")
            subprocess.run([sys.executable, str(folder / "expand.py"), str(dest), "--first", str(first),
                            "--count", str(count)], check=True, capture_output=True)
            made[first, count] = dest
        return made[first, count]

    return expand


@pytest.fixture(scope="session")
def elevation_tool() -> ModuleType:
    """tools/kitti_elevation_correction.py as a module (the tools are scripts, not part of the package)."""
    import importlib.util

    path = REPO / "tools" / "kitti_elevation_correction.py"
    spec = importlib.util.spec_from_file_location("kitti_elevation_correction", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def shipped_model() -> Path:
    """The shipped default model (package data of every release); in CI its absence is a failure, not a skip."""
    import rdmnet_core.model.backbone  # noqa: F401  (a broken install fails here, never skips)
    from rdmnet_core.checkpoints import CheckpointError, default_checkpoint_path

    try:
        return default_checkpoint_path()
    except CheckpointError as exc:
        if os.environ.get("CI"):
            pytest.fail(str(exc))
        pytest.skip(str(exc))


@pytest.fixture(scope="session")
def test_device() -> str:
    if TEST_DEVICE.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            pytest.fail(f"RDMNET_TEST_DEVICE={TEST_DEVICE} but torch sees no CUDA device")
    return TEST_DEVICE
