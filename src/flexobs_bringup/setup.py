from setuptools import find_packages, setup

package_name = "flexobs_bringup"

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
    description="The flexobs demos (open and closed loop) and their process, priority and DDS tools.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "demo = flexobs_bringup.demo:main",
        "closed_loop_demo = flexobs_bringup.closed_loop:main",
    ]},
)
