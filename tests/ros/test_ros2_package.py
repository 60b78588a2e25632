"""clients/ros2 (the rclpy node) checked without ROS: rclpy cannot be installed here, so its files are read
as text and AST. The package layout, the declared dependencies against the imports, the parameters against
config/silica.yaml, the entry point, and the one helper of its own (numpy -> rclpy array fields)."""

from __future__ import annotations

import array
import ast
import configparser
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import yaml

from silica_protocol.ros import frames

PKG = Path(__file__).resolve().parents[2] / "clients" / "ros2"
NODE = PKG / "silica_ros" / "node.py"
LAUNCH = PKG / "launch" / "silica.launch.py"


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def _assigned(path: Path, name: str) -> ast.expr:
    for node in _tree(path).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == name for t in node.targets):
            return node.value
    raise AssertionError(f"{name} not assigned in {path}")


def test_package_xml_declares_every_ros_package_the_node_and_launch_file_import():
    root = ET.parse(PKG / "package.xml").getroot()
    assert root.get("format") == "3" and root.findtext("name") == "silica_ros"
    assert root.find("export/build_type").text == "ament_python"
    depends = {e.text for e in root.iter("exec_depend")}
    plain_python = {"__future__", "array", "os", "silica_protocol", "silica_client"}
    imported = (_imports(NODE) | _imports(LAUNCH)) - plain_python
    assert imported == {"rclpy", "message_filters", "builtin_interfaces", "diagnostic_msgs", "sensor_msgs", "std_msgs",
                        "launch", "launch_ros", "ament_index_python"}
    assert imported <= depends, imported - depends


def test_setup_installs_the_marker_launch_and_config_and_the_entry_point_exists():
    setup = _tree(PKG / "setup.py")
    assert ast.literal_eval(_assigned(PKG / "setup.py", "PACKAGE")) == "silica_ros"
    assert (PKG / "resource" / "silica_ros").is_file()
    text = (PKG / "setup.py").read_text()
    assert '"console_scripts": ["silica_node = silica_ros.node:main"]' in text
    assert {n.name for n in _tree(NODE).body if isinstance(n, ast.FunctionDef)} >= {"main", "rclpy_array"}
    assert list(PKG.glob("launch/*.launch.py")) == [LAUNCH] and list(PKG.glob("config/*.yaml"))
    assert any(isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup" for n in ast.walk(setup))
    cfg = configparser.ConfigParser()
    cfg.read(PKG / "setup.cfg")  # where `ros2 run silica_ros silica_node` looks for the executable
    assert cfg["develop"]["script_dir"] == cfg["install"]["install_scripts"] == "$base/lib/silica_ros"
    launch = LAUNCH.read_text()
    assert 'package="silica_ros", executable="silica_node", name="silica"' in launch


def test_the_parameters_file_lists_every_declared_parameter_with_its_default():
    source = ast.unparse(_assigned(NODE, "PARAMETERS"))
    params = eval(source, {"list": list, "OUTPUTS": frames.OUTPUTS})  # noqa: S307 - our own literal
    doc = yaml.safe_load((PKG / "config" / "silica.yaml").read_text())
    assert list(doc) == ["silica"] and 'super().__init__("silica")' in NODE.read_text()
    file_params = doc["silica"]["ros__parameters"]
    assert list(file_params) == list(params)
    for name, default in params.items():  # rclpy refuses a value whose type is not the declared default's
        assert type(file_params[name]) is type(default) and file_params[name] == default, name
    assert frames.check_outputs(params["outputs"]) == frames.OUTPUTS
    transports = ast.unparse(_assigned(NODE, "COLOR_TRANSPORTS")) + ast.unparse(_assigned(NODE, "DEPTH_TRANSPORTS"))
    assert all(f"'{params[k]}'" in transports for k in ("color_transport", "depth_transport"))


def test_the_node_imports_only_names_that_silica_core_ros_has():
    import importlib

    for node in ast.walk(_tree(NODE)):
        if isinstance(node, ast.ImportFrom) and node.module.startswith("silica_core"):
            mod = importlib.import_module(node.module)
            assert all(hasattr(mod, a.name) for a in node.names), node.module


def test_rclpy_array_gives_what_rclpy_setters_take():
    fn = next(n for n in _tree(NODE).body if isinstance(n, ast.FunctionDef) and n.name == "rclpy_array")
    scope: dict = {"array": array}
    exec(compile(ast.Module([fn], []), str(NODE), "exec"), scope)  # noqa: S102 - the node's own function
    rclpy_array = scope["rclpy_array"]
    data = rclpy_array("data", np.arange(5, dtype=np.uint8))
    assert isinstance(data, array.array) and data.typecode == "B" and list(data) == [0, 1, 2, 3, 4]
    d = rclpy_array("d", np.array([0.5, -1.0]))
    assert isinstance(d, array.array) and d.typecode == "d" and list(d) == [0.5, -1.0]
    k = rclpy_array("k", np.arange(9, dtype=np.float64))
    assert k == [float(i) for i in range(9)] and all(type(x) is float for x in k)
