#!/usr/bin/env bash
# Build MAD-ICP 0.0.10 (the opt-in third peer of `rdmnet compare --methods mad-icp`) from the package registries
# and install it into the Python environment of $PYTHON (default: `python`, e.g. the activated .venv):
#
#     PYTHON=.venv/bin/python tools/install_mad_icp.sh
#
# Why a script and not an extra of this package: mad-icp is a C++ source distribution whose metadata pins
# rosbags==0.9.23, PyYAML==6.0.1, open3d and others, which conflict with this package (rosbags>=0.11) and which its
# odometry does not use; it is installed with --no-deps. What its build needs comes from PyPI: its build backend
# (scikit-build-core, held below 0.10: its pyproject sets `cmake.verbose`, an error from 0.10 on), pybind11, cmake
# and ninja (fetched by the build), and Eigen 3.4 headers from the `cmeel-eigen` wheel (without an Eigen its CMake
# tries to download one from GitLab and fails offline). The one system requirement is a C++17 compiler with
# OpenMP (Debian: `apt-get install g++`, which brings libgomp). About 2-3 min on 2 cores.
set -euo pipefail
PY=${PYTHON:-python}
command -v c++ >/dev/null || { echo "install_mad_icp.sh: no C++ compiler (Debian: apt-get install g++)" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$PY" -m pip download -q --no-deps -d "$work/dl" "cmeel-eigen==3.4.1"
"$PY" -m pip install -q --no-deps --target "$work/eigen" "$work"/dl/cmeel_eigen-*.whl
eigen_dir=$(dirname "$(find "$work/eigen" -name Eigen3Config.cmake | head -n 1)")
echo "scikit-build-core<0.10" > "$work/constraints.txt"
PIP_CONSTRAINT="$work/constraints.txt" CMAKE_ARGS="-DEigen3_DIR=$eigen_dir" \
  CMAKE_BUILD_PARALLEL_LEVEL="${CMAKE_BUILD_PARALLEL_LEVEL:-$(nproc)}" \
  "$PY" -m pip wheel -q --no-deps --no-cache-dir -w "$work/wheels" "mad-icp==0.0.10"
"$PY" -m pip install -q --no-deps "$work"/wheels/mad_icp-0.0.10-*.whl
"$PY" -c "from mad_icp.src.pybind.pypeline import Pipeline; import importlib.metadata as m; \
print('MAD-ICP', m.version('mad-icp'), 'installed')"
