"""ament_python packaging for cert_mppi_ros (colcon build, and pip install -e . in a venv)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "cert_mppi_ros"

# Executables: `ros2 run cert_mppi_ros <name>` after colcon build; on PATH in a venv.
CONSOLE_SCRIPTS = [
    "cert-mppi = cert_mppi_ros.cli.main:main",
    "plant = cert_mppi_ros.nodes.plant:main",
    "estimator = cert_mppi_ros.nodes.estimator:main",
    "controller = cert_mppi_ros.nodes.controller:main",
    "certificate_monitor = cert_mppi_ros.nodes.certificate_monitor:main",
    "recorder = cert_mppi_ros.nodes.recorder:main",
    "exciter = cert_mppi_ros.nodes.exciter:main",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    package_data={PACKAGE: ["models/*/*", "models/*"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),  # ros2 launch cert_mppi_ros ...
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="cert_mppi_ros maintainers",
    maintainer_email="maintainers@cert-mppi-ros.invalid",
    description="Certified data-driven models and ICODE-MPPI path tracking for ROS 2 Jazzy.",
    license="Apache-2.0",
    entry_points={"console_scripts": CONSOLE_SCRIPTS},
)
