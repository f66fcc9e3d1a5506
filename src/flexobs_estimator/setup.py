from glob import glob

from setuptools import find_packages, setup

package_name = "flexobs_estimator"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config",
         glob("config/*.yaml") + glob("config/*.rviz") + glob("config/*.json")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="flexobs developers",
    maintainer_email="flexobs-dev@example.com",
    description="Reduced-order EKF estimator node, marker node and bag tools of flexobs.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "estimator_node = flexobs_estimator.estimator_node:main",
        "marker_node = flexobs_estimator.marker_node:main",
    ]},
)
