"""ament_python build script for isps_ros (also a plain ``pip install .``)."""
from glob import glob

from setuptools import find_packages, setup

package_name = "isps_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=["isps_ros", "isps_ros.*", "sim_nodes", "sim_nodes.*"]),
    package_data={"isps_ros.learners": ["step_sizes.json"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/bags", glob("bags/*.mcap")),
    ],
    # gymnasium[mujoco]: the gym:<id> testbeds and gym_sim (MuJoCo tasks need the extra)
    install_requires=["numpy>=1.24", "scipy>=1.10", "mcap>=1.1", "mcap-ros2-support>=0.5",
                      "gymnasium[mujoco]>=1.0,<2"],
    extras_require={
        # ROS 2 Jazzy from PyPI wheels, for machines without a sourced distro.
        "ros": [
            "ros-jazzy-rclpy",
            "ros-jazzy-std-msgs",
            "ros-jazzy-diagnostic-msgs",
            "ros-jazzy-rmw-fastrtps-cpp",
            "ros-jazzy-ament-index-python",
        ],
        # colcon: the test of the ament_python layout builds the package with colcon
        "test": [
            "pytest", "pytest-timeout", "rosbags", "matplotlib", "cma", "scikit-optimize", "hypothesis",
            "colcon-core", "colcon-ros", "colcon-python-setup-py", "colcon-library-path",
        ],
        "comparators": ["cma", "scikit-optimize"],
        "experiments": ["matplotlib", "cma", "scikit-optimize"],
    },
    zip_safe=True,
    maintainer="isps_ros developers",
    maintainer_email="isps@example.com",
    description="Importance-sampled policy search over all past trials (Tang and Abbeel 2010) for ROS 2.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "isps = isps_ros.cli:main",
            "learner = isps_ros.learner_node:main",
            "lqr_sim = sim_nodes.lqr_sim:main",
            "cartpole_sim = sim_nodes.cartpole_sim:main",
            "mountain_car_sim = sim_nodes.mountain_car_sim:main",
            "acrobot_sim = sim_nodes.acrobot_sim:main",
            "gym_sim = sim_nodes.gym_sim:main",
        ],
    },
)
