from setuptools import find_packages, setup

package_name = "flexobs_core"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={package_name: ["data/*.yaml", "data/*.md", "data/campaigns/*.yaml", "data/sensor_profiles/*.yaml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools", "numpy", "scipy", "pyyaml"],
    zip_safe=False,
    maintainer="flexobs developers",
    maintainer_email="flexobs-dev@example.com",
    description="ROS-free numerical core of flexobs (model, reduction, observer).",
    license="Apache-2.0",
    entry_points={"console_scripts": []},
)
