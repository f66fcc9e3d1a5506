from glob import glob

from setuptools import find_packages, setup

package_name = "flexobs_controller"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="flexobs developers",
    maintainer_email="flexobs-dev@example.com",
    description="Example controller closing the loop on the flexobs estimate.",
    license="Apache-2.0",
    entry_points={"console_scripts": ["controller_node = flexobs_controller.controller_node:main"]},
)
