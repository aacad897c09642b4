import glob
import os
import runpy

from setuptools import find_packages, setup

package_name = "boxpush_ros"
HERE = os.path.dirname(os.path.abspath(__file__))

# Load the executable registry without importing the boxpush_ros package.
EXECUTABLES = runpy.run_path(
    os.path.join(HERE, package_name, "executables.py"))["EXECUTABLES"]


def _files(pattern):
    """Regular files matching pattern (relative to setup.py); [] if none."""
    return sorted(
        os.path.relpath(p, HERE)
        for p in glob.glob(os.path.join(HERE, pattern))
        if os.path.isfile(p))


data_files = [
    ("share/ament_index/resource_index/packages",
     ["resource/" + package_name]),
    ("share/" + package_name, ["package.xml"]),
]
for sub in ("msg_docs", "config"):
    files = _files(os.path.join(sub, "*"))
    if files:
        data_files.append(("share/%s/%s" % (package_name, sub), files))

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=data_files,
    install_requires=["setuptools", "numpy"],
    zip_safe=True,
    maintainer="boxpush_ros maintainers",
    maintainer_email="boxpush-ros@users.noreply.github.com",
    description="Box-pushing RL experiments on ROS 2 Jazzy (rclpy)",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "%s = %s" % (name, target)
            for name, target in sorted(EXECUTABLES.items())
        ],
    },
)
