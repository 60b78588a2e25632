"""clients/ros2 (the rclpy node) read as files, without ROS (tests/ros/test_ros2_node.py runs it on real rclpy):
the package layout, the declared dependencies against the imports, the parameters against config/silica.yaml
and config/params.yaml, the launch files, the entry point, the paper's parameter names and their mapping,
and the numpy -> rclpy array helper."""

from __future__ import annotations

import array
import ast
import configparser
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import yaml

from silica_protocol.ros import frames

PKG = Path(__file__).resolve().parents[2] / "clients" / "ros2"
NODE = PKG / "silica_ros" / "node.py"
LAUNCH = PKG / "launch" / "silica.launch.py"
PAPER_LAUNCH = PKG / "launch" / "paper.launch.py"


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
    plain_python = {"__future__", "array", "os", "collections", "silica_protocol", "silica_client", "silica_ros"}
    modules = [NODE, LAUNCH, PAPER_LAUNCH, *(PKG / "silica_ros").glob("*.py")]
    imported = set().union(*map(_imports, modules)) - plain_python - {"bisect", "itertools", "dataclasses", "typing",
                                                                       "threading"}
    assert imported == {"rclpy", "builtin_interfaces", "diagnostic_msgs", "rcl_interfaces", "sensor_msgs", "std_msgs",
                        "launch", "launch_ros", "ament_index_python"}
    assert imported <= depends, imported - depends
    assert "message_filters" not in depends  # no wheel, no rosdep need: silica_ros.sync


def test_setup_installs_the_marker_launch_and_config_and_the_entry_point_exists():
    setup = _tree(PKG / "setup.py")
    assert ast.literal_eval(_assigned(PKG / "setup.py", "PACKAGE")) == "silica_ros"
    assert (PKG / "resource" / "silica_ros").is_file()
    text = (PKG / "setup.py").read_text()
    assert '"console_scripts": ["silica_node = silica_ros.node:main"]' in text
    assert {n.name for n in _tree(NODE).body if isinstance(n, ast.FunctionDef)} >= {"main", "rclpy_array"}
    assert sorted(PKG.glob("launch/*.launch.py")) == sorted([LAUNCH, PAPER_LAUNCH])
    assert {p.name for p in PKG.glob("config/*.yaml")} == {"silica.yaml", "params.yaml"}
    assert any(isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup" for n in ast.walk(setup))
    cfg = configparser.ConfigParser()
    cfg.read(PKG / "setup.cfg")  # where `ros2 run silica_ros silica_node` looks for the executable
    assert cfg["develop"]["script_dir"] == cfg["install"]["install_scripts"] == "$base/lib/silica_ros"
    launch = LAUNCH.read_text()
    assert 'package="silica_ros", executable="silica_node", name="silica"' in launch
    paper = PAPER_LAUNCH.read_text()  # under the paper's node's name, so its params.yaml (/silica_node:) applies
    assert 'package="silica_ros", executable="silica_node", name="silica_node"' in paper
    assert '"config", "params.yaml"' in paper and 'params.append({"url": url})' in paper


def _flat(tree: dict, prefix: str = "") -> dict:
    """A ros__parameters mapping with nested keys as ROS 2 reads it: dotted names."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_the_parameters_file_lists_every_declared_parameter_with_its_default():
    from silica_ros import settings

    params = settings.PARAMETERS
    doc = yaml.safe_load((PKG / "config" / "silica.yaml").read_text())
    assert list(doc) == ["silica"] and 'super().__init__("silica")' in NODE.read_text()
    file_params = _flat(doc["silica"]["ros__parameters"])
    assert list(file_params) == list(params)
    for name, default in params.items():  # rclpy refuses a value whose type is not the declared default's
        assert type(file_params[name]) is type(default) and file_params[name] == default, name
    assert frames.check_outputs(params["outputs"]) == frames.OUTPUTS
    settings.resolve(dict(params), {})  # the defaults are valid


def test_the_papers_params_file_is_that_nodes_with_the_url_added():
    """config/params.yaml holds the paper's node's parameters (rtarun1/Silica config/params.yaml, their names
    and values as in that file), plus url; every one is a name this node accepts."""
    from silica_ros import settings

    doc = yaml.safe_load((PKG / "config" / "params.yaml").read_text())
    assert list(doc) == ["/silica_node"]
    given = doc["/silica_node"]["ros__parameters"]
    theirs = {"pretrained_model_name_or_path": "silica-mirage/silica-v1-0", "enable_xformers": True, "threshold": 0.5,
              "processing_res": 512, "timestep": 999, "seed": 42, "pc_step": 4,
              "rgb_topic_in": "/camera1/camera1/color/image_raw",
              "depth_topic_in": "/camera1/camera1/aligned_depth_to_color/image_raw",
              "camera_info_topic": "/camera1/camera1/color/camera_info", "rgb_topic_out": "image_glass",
              "depth_topic_out": "depth_glass", "pointcloud_topic_out": "points_glass"}
    assert given == {"url": "http://127.0.0.1:8000", **theirs}
    assert set(theirs) == set(settings.PAPER)
    s, notes = settings.resolve({**settings.PARAMETERS, "url": given["url"]}, theirs)
    assert (s["color_topic"], s["depth_topic"], s["info_topic"]) == (theirs["rgb_topic_in"], theirs["depth_topic_in"],
                                                                    theirs["camera_info_topic"])
    assert s["outputs"] == ["overlay", "fused_depth", "points", "camera_info"]
    assert [settings.topic(s, n) for n in s["outputs"]] == ["image_glass", "depth_glass", "points_glass",
                                                            "/silica/camera_info"]
    assert (s["point_stride"], s["point_color"]) == (4, "overlay")
    assert (s["expect.mask_threshold"], s["expect.processing_resolution"], s["expect.timestep"]) == (0.5, 512, 999)
    assert any("pretrained_model_name_or_path" in n for n in notes)
    # the service's model is compared with what the paper's file expects
    assert settings.model_mismatches(s, {"mask_threshold": 0.5, "processing_resolution": 512, "timestep": 999}) == []
    assert settings.model_mismatches(s, {"mask_threshold": 0.5, "processing_resolution": 80, "timestep": 999}) == [
        "the service's model has processing_resolution 80, not 512 (expect.processing_resolution): the service "
        "decides it"]
    assert settings.model_mismatches(dict(settings.PARAMETERS), {"processing_resolution": 80}) == []  # unset: any


def test_parameters_are_checked_and_the_two_names_of_one_setting_must_agree():
    from silica_ros import settings

    base = dict(settings.PARAMETERS)
    s, _ = settings.resolve({**base, "point_stride": 4}, {"pc_step": 4})  # both given, the same: fine
    assert s["point_stride"] == 4
    with pytest.raises(ValueError, match="pc_step=2 .* and point_stride=4 disagree"):
        settings.resolve({**base, "point_stride": 4}, {"pc_step": 2})
    own, _ = settings.resolve({**base, "outputs": ["glass_mask"]}, {"depth_topic_out": "d"})
    assert own["outputs"] == ["glass_mask"]  # an explicit outputs list is kept
    for bad, match in [({"input_qos.reliability": "sometimes"}, "input_qos.reliability must be one of reliable"),
                       ({"output_qos.depth": 0}, "output_qos.depth must be >= 1"),
                       ({"outputs": ["mask"]}, "unknown"), ({"point_color": "red"}, "point_color"),
                       ({"queue_size": 0}, "queue_size"), ({"color_transport": "theora"}, "color_transport")]:
        with pytest.raises(ValueError, match=match):
            settings.resolve({**base, **bad}, {})
    with pytest.raises(ValueError, match="not parameters of the paper's node"):
        settings.resolve(base, {"rgb_topic": "x"})
    assert settings.qos(base, "input_qos") == {"reliability": "reliable", "depth": 10, "durability": "volatile"}
    assert settings.topic(base, "points") == "/silica/points"
    opts = settings.bridge_options(base, "env-key")
    assert opts["api_key"] == "env-key" and opts["stream_options"] == settings.STREAM_OPTIONS


def test_the_node_imports_only_names_that_the_protocol_and_the_sdk_have():
    import importlib

    for node in ast.walk(_tree(NODE)):
        if isinstance(node, ast.ImportFrom) and node.module.startswith(("silica_protocol", "silica_client", "silica_ros")):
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
