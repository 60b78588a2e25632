"""ament_python package of the SILICA ROS 2 node (colcon build; docs/ros2.md)."""

from glob import glob

from setuptools import setup

PACKAGE = "silica_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="SILICA maintainers",
    maintainer_email="silica@example.com",
    description="ROS 2 node for the SILICA service: glass mask, glass-repaired depth and a point cloud",
    license="Apache-2.0",
    entry_points={"console_scripts": ["silica_node = silica_ros.node:main"]},
)
