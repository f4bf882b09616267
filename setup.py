"""rdmnet_ros: an ament_python package that also installs with plain pip into a Python 3.11 venv.

ROS client libraries are an extra (``[ros]``): on a full Jazzy install (colcon workspace) they come from the
distribution, in a plain venv from the ``ros-jazzy-*`` wheels on PyPI.
"""
from glob import glob

from setuptools import find_packages, setup

package_name = "rdmnet_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["rdmnet_core", "rdmnet_core.*", "rdmnet_ros", "rdmnet_ros.*"]),
    package_data={"rdmnet_core": ["weights/*.pth", "weights/*.tar", "weights/*.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/rviz", glob("rviz/*.rviz")),
    ],
    python_requires=">=3.10",
    install_requires=[
        "setuptools",
        "numpy>=1.24",
        "scipy>=1.10",
        # The CPU wheel; GPU users install a CUDA build of the same version first (see README).
        "torch==2.13.0",
        "pyyaml>=6",
        "tqdm>=4.60",
        "matplotlib>=3.7",
        "rosbags>=0.11",
        "mcap>=1.1",
        "small-gicp>=1.0",
        # KISS-Matcher: the engine's prior-free global registration over gaps (rdmnet_core/recovery)
        "kiss-matcher>=1.0.2",
        # numpy's OpenBLAS on one thread in the engine's processes (rdmnet_core/threads.py)
        "threadpoolctl>=3.1",
    ],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        # The peer LiDAR odometries that `rdmnet compare` benchmarks against.
        "bench": ["kiss-icp>=1.3", "genz-icp>=0.3"],
        # No extra for MAD-ICP (the third peer, `rdmnet compare --methods mad-icp`): mad-icp 0.0.10 pins
        # rosbags==0.9.23 against our rosbags>=0.11 (pip: ResolutionImpossible), and its sdist only builds with
        # scikit-build-core<0.10 and an Eigen 3. tools/install_mad_icp.sh builds it from PyPI (Eigen from the
        # cmeel-eigen wheel) and installs it with --no-deps; a C++ compiler is its one system requirement.
        # `rdmnet batch --ray / --ray-address`: fleet replay on a local Ray or a Ray cluster.
        "fleet": ["ray>=2.9"],
        "test": ["pytest>=7", "pyarrow>=12", "kiss-icp>=1.3", "genz-icp>=0.3", "evo>=1.30", "ray>=2.9"],
    },
    zip_safe=True,
    maintainer="rdmnet_ros developers",
    maintainer_email="rdmnet-ros@example.com",
    description="RDMNet learned LiDAR registration as ROS 2 odometry",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "rdmnet = rdmnet_core.cli:main",
            "rdmnet_node = rdmnet_ros.node:main",
            "rdmnet_play = rdmnet_ros.play:cli_main",
        ],
    },
)
