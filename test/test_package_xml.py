"""package.xml declares every third-party module the code and the tests import (issue 12).

Each top-level import of isps_ros/, sim_nodes/, test/, bench/ and scripts/ that is not
the standard library or this package must map to a dependency key in package.xml, or
be one of the documented PyPI-only modules (README, "colcon").
"""
import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: top-level module -> (package.xml tag, rosdep key)
DECLARED = {
    "rclpy": ("exec_depend", "rclpy"),
    "rcl_interfaces": ("exec_depend", "rcl_interfaces"),
    "std_msgs": ("exec_depend", "std_msgs"),
    "diagnostic_msgs": ("exec_depend", "diagnostic_msgs"),
    "ament_index_python": ("exec_depend", "ament_index_python"),
    "numpy": ("exec_depend", "python3-numpy"),
    "scipy": ("exec_depend", "python3-scipy"),
    "mcap": ("exec_depend", "mcap-ros2-support"),  # mcap-ros2-support requires mcap
    "mcap_ros2": ("exec_depend", "mcap-ros2-support"),
    "gymnasium": ("exec_depend", "python3-gymnasium-pip"),
    "pytest": ("test_depend", "python3-pytest"),
    "matplotlib": ("test_depend", "python3-matplotlib"),
    "hypothesis": ("test_depend", "python3-hypothesis"),
}
#: imported, but without a rosdep key: installed by the README's pip line (and setup.py)
PYPI_ONLY = {"rosbags", "cma", "mujoco", "skopt"}
#: our own top-level packages and test helpers, and the bench scripts, which import one another
LOCAL = {"isps_ros", "sim_nodes", "toy", "gym_policies", "test_learners", "test_reliability", "conftest"} | {
    p.stem for p in (ROOT / "bench").glob("*.py")}


def _imports():
    found = {}
    for d in ("isps_ros", "sim_nodes", "test", "bench", "scripts"):
        for path in (ROOT / d).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                for n in names:
                    found.setdefault(n.split(".")[0], path.relative_to(ROOT))
    return found


def test_every_imported_module_is_declared():
    deps = {(e.tag, e.text.strip()) for e in ET.parse(ROOT / "package.xml").getroot() if e.text}
    missing = []
    for mod, where in sorted(_imports().items()):
        if mod in sys.stdlib_module_names or mod in LOCAL or mod in PYPI_ONLY or mod == "__future__":
            continue
        if mod not in DECLARED:
            missing.append(f"{mod} (imported in {where}) has no entry in test_package_xml.DECLARED")
        elif DECLARED[mod] not in deps:
            missing.append(f"{mod} (imported in {where}): package.xml lacks <{DECLARED[mod][0]}>{DECLARED[mod][1]}")
    assert not missing, "\n".join(missing)


def test_pypi_only_modules_are_in_the_readme_pip_line():
    readme = (ROOT / "README.md").read_text()
    for mod in sorted(PYPI_ONLY):
        assert mod in readme.split("## With a ROS 2 distro")[1].split("\n## ")[0], mod
