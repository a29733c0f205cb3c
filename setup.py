"""ament_python package lc2: installs lc2_core, lc2_ros, config/ and launch/."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "lc2"

# ROS node executables: `ros2 run lc2 <name>` on a full install, `lc2-<name>` here.
NODES = {
    "range_image_node": "lc2_ros.range_image_node:main",
    "encoder_node": "lc2_ros.encoder_node:main",
    "retrieval_node": "lc2_ros.retrieval_node:main",
    "pose_graph_node": "lc2_ros.pose_graph_node:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["lc2_core", "lc2_core.*", "lc2_ros", "lc2_ros.*"]),
    package_data={"lc2_core": ["presets/*.yaml", "models/*/*"], "lc2_ros": ["*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="lc2 developers",
    maintainer_email="dev@lc2.invalid",
    description="Cross-modal LiDAR-to-camera relocalization ((LC)^2) for ROS 2",
    license="BSD-3-Clause",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "lc2 = lc2_core.cli.main:main",
            *[f"{name} = {target}" for name, target in NODES.items()],
            *[f"lc2-{name.replace('_', '-')} = {target}" for name, target in NODES.items()],
        ],
    },
)
