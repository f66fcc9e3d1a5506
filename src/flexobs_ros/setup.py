from setuptools import find_packages, setup

package_name = "flexobs_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="flexobs developers",
    maintainer_email="flexobs-dev@example.com",
    description="ROS helpers shared by the flexobs nodes (validated parameters).",
    license="Apache-2.0",
)
