"""Every node's --help lists its parameters (type, default, description), exactly the ones
the node declares; the executor is an option, not an environment variable."""

import importlib

import pytest

# executable -> (module in boxpush_ros.nodes, node class, main function, parameter list)
NODES = {"world_sim": ("world_sim", "WorldSimNode", "main", "PARAMETERS"),
         "learner": ("learner", "LearnerNode", "main", "PARAMETERS"),
         "recorder": ("recorder", "RecorderNode", "main", "PARAMETERS"),
         "foxglove_bridge": ("foxglove_bridge", "FoxgloveBridgeNode", "main", "PARAMETERS"),
         "batch_world_sim": ("batch", "BatchWorldSimNode", "world_main", "WORLD_PARAMETERS"),
         "batch_learner": ("batch", "BatchLearnerNode", "learner_main", "LEARNER_PARAMETERS")}


def _node(name):
    """(module, node class, main, parameters) of executable ``name``."""
    module_name, cls_name, main_name, params_name = NODES[name]
    module = importlib.import_module(f"boxpush_ros.nodes.{module_name}")
    return (module, getattr(module, cls_name), getattr(module, main_name),
            getattr(module, params_name))


def help_text(name, capsys):
    _module, _cls, main, params = _node(name)
    assert main(["--help"]) == 0
    return capsys.readouterr().out, params


def test_every_node_executable_is_listed():
    from boxpush_ros.executables import EXECUTABLES
    for name, (module, _cls, main, _params) in NODES.items():
        assert EXECUTABLES[name] == f"boxpush_ros.nodes.{module}:{main}"


@pytest.mark.parametrize("name", sorted(NODES))
def test_help_lists_every_parameter_with_default_and_description(name, capsys):
    out, params = help_text(name, capsys)
    assert "--executor {events,single}" in out
    listed = [line.strip() for line in out.splitlines() if line.startswith("  ") and " (" in line
              and "default" in line]
    for p in params:
        line = next((entry for entry in listed if entry.startswith(f"{p.name} (")), None)
        assert line is not None, f"{p.name} missing from {name} --help"
        assert "default" in line and p.doc in line, line


def test_help_shows_concrete_defaults_ranges_and_choices(capsys):
    out, _ = help_text("world_sim", capsys)
    assert "step_timeout (float, default 5; range [0.001, 1000000]): seconds to wait" in out
    assert "on_timeout (string, default 'wait'; one of wait)" in out
    assert "alpha (float, default 0.3; range (0, 1]): learning rate (paper)" in out
    out, _ = help_text("recorder", capsys)
    assert "chunk_size (int, default 786432; range [1024, 67108864])" in out
    assert "exit_when_done (bool, default true)" in out


def test_bad_option_exits_2(capsys):
    from boxpush_ros.nodes import learner
    assert learner.main(["--executor", "threads"]) == 2
    assert "invalid choice: 'threads'" in capsys.readouterr().err


@pytest.mark.ros
def test_help_lists_exactly_what_the_nodes_declare(ros_env, tmp_path, monkeypatch):
    import rclpy
    from rclpy.parameter import Parameter

    monkeypatch.setenv("ROS_DOMAIN_ID", ros_env["ROS_DOMAIN_ID"])
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        for name in NODES:
            _module, cls, _main, params = _node(name)
            overrides = {"recorder": [Parameter("output", value=str(tmp_path / "bag"))],
                         "foxglove_bridge": [Parameter("port", value=0)]}.get(name, [])
            node = cls(context=context, parameter_overrides=overrides)
            try:
                declared = set(node._parameters) - {"use_sim_time", "start_type_description_service"}
                assert declared == {p.name for p in params}, name
                for p in params:
                    if p.name not in ("output", "port"):
                        assert node.get_parameter(p.name).value == p.default, p.name
                    assert node.describe_parameter(p.name).description == p.doc
            finally:
                node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
