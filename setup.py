"""ament_python package definition for heli_2dof.

`colcon build` installs the node executables into lib/heli_2dof (see setup.cfg), which is
where `ros2 run heli_2dof <exe>` looks.  `pip install -e .` installs the same entry points
into the virtual environment's bin/.
"""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "heli_2dof"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "benchmarks"]),
    package_data={"": ["py.typed"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=False,
    maintainer="heli_2dof maintainers",
    maintainer_email="maintainers@heli-2dof.invalid",
    description="Adaptive neural fault-tolerant control of a 2-DOF helicopter on ROS 2 Jazzy",
    license="Apache-2.0",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "heli = heli_2dof.cli.main:main",
            "plant_sim = heli_2dof.ros.nodes.plant_sim:main",
            "fault_injector = heli_2dof.ros.nodes.fault_injector:main",
            "reference = heli_2dof.ros.nodes.reference:main",
            "adaptive_controller = heli_2dof.ros.nodes.controllers:adaptive_main",
            "lqr_controller = heli_2dof.ros.nodes.controllers:lqr_main",
            "recorder = heli_2dof.ros.nodes.recorder:main",
            "replay = heli_2dof.ros.nodes.replay:main",
            "heli_container = heli_2dof.ros.container:console_main",
            "heli_start = heli_2dof.ros.launcher:start_console",
        ],
    },
)
