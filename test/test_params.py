"""The parameter schemas: docs/parameters.md, --set type switches, and the nodes' declarations,
descriptors and runtime validation generated from them (heli_common.schema, heli_2dof.contract.params).

The node tests build the nodes in this process on the worker's private domain (conftest.py)
and change parameters through rclpy's parameter services, as ``ros2 param set`` does.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from heli_2dof.contract import params as P
from heli_2dof.sim.config import apply_overrides, core_section, load_config
from heli_2dof.sim.scenario import build_scenario
from heli_common.errors import ConfigError
from heli_common.schema import FLOAT, FLOATS, Param, Section
from heli_faults.faults import BiasStep, SinusoidalBias, faultset_from_config
from heli_reference.references import REFERENCE_SCHEMA, StepReference, reference_from_config

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "config").glob("*.yaml"))
REALTIME = ROOT / "config" / "realtime.yaml"


# --------------------------------------------------------------------------- docs/parameters.md
def test_parameters_md_is_generated_from_the_schemas():
    committed = (ROOT / "docs" / "parameters.md").read_text(encoding="utf-8")
    assert committed == P.markdown(), "docs/parameters.md is stale: python -m heli_2dof.contract.params --write"
    assert P.main(["--check"]) == 0


def _keys(section: dict, prefix: str = "") -> set[str]:
    out = set()
    for k, v in section.items():
        if isinstance(v, dict):
            out |= _keys(v, f"{prefix}{k}.")
        else:
            out.add(f"{prefix}{k}")
    return out


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_key_of_every_shipped_config_is_documented(path):
    assert {p.name for p in SHIPPED} >= {"paper.yaml", "realtime.yaml"}
    text = (ROOT / "docs" / "parameters.md").read_text(encoding="utf-8")
    data = yaml.safe_load(path.read_text())
    assert data, path
    for name, section in data.items():
        node = name.rsplit("/", 1)[-1]  # the sections apply in any namespace: /**/<node>
        documented = P.documented_keys(node)
        assert f"## `{node}`" in text, node
        for key in _keys(section["ros__parameters"]):
            parts = key.split(".")
            name = f"faults.*.{parts[-1]}" if parts[0] == "faults" else key
            assert name in documented, (path.name, node, key)
            assert f"`{'faults.<name>.' + parts[-1] if parts[0] == 'faults' else key}`" in text, (node, key)


def test_schema_words_and_parsing():
    p = Param("x", FLOAT, 1.0, "a gain", positive=True, high=10.0)
    assert p.accepts() == "a finite number in (0, 10]"
    assert p.parse("s.x", 2) == 2.0 and isinstance(p.parse("s.x", 2), float)
    with pytest.raises(ConfigError, match=r"^s\.x: expected a positive number \(> 0\), got 0$"):
        p.parse("s.x", 0)
    with pytest.raises(ConfigError, match=r"^s\.x: expected a number in \(0, 10\.0\], got 11\.0$"):
        p.parse("s.x", 11.0)
    v = Param("v", FLOATS, [1.0, 1.0], "a pair", size=2, nonnegative=True)
    assert v.accepts() == "2 non-negative finite numbers" and v.plain(v.parse("s.v", [1, 2])) == [1.0, 2.0]
    sec = Section("s", (p, v))
    assert sec.parse({"x": 3}, defaults=True) == {"x": 3.0, "v": pytest.approx([1.0, 1.0])}
    with pytest.raises(ConfigError, match=r"^s: unknown key 'y'; valid keys are: v, x$"):
        sec.parse({"y": 1})


def test_schemas_load_without_rclpy():
    code = ("import sys, heli_common.schema, heli_sim.plant, heli_controller.adaptive, heli_controller.lqr, "
            "heli_faults.faults, heli_reference.references, heli_2dof.contract.params, heli_2dof.sim.config; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rcl_interfaces')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


def test_reference_schema_defaults_are_the_classes_defaults():
    from heli_reference import references as R

    for kind, cls in R._CLASSES.items():
        assert repr(reference_from_config({"type": kind})) == repr(cls()), kind
    assert set(REFERENCE_SCHEMA.variants) == set(R.REFERENCE_TYPES)


# --------------------------------------------------------------------------- --set type switches
def test_set_reference_type_drops_the_old_types_keys():
    cfg = load_config(REALTIME)
    assert "frequency_rad_s" in cfg["reference"]
    out = apply_overrides(cfg, ["reference.type=step", "reference.step_time_s=2.0"])
    assert set(out["reference"]) == {"type", "amplitude_deg", "offset_deg", "step_time_s"}
    ref = reference_from_config(core_section(out, "reference"))
    assert isinstance(ref, StepReference) and ref.step_time_s == 2.0
    assert ref.amplitude.tolist() == pytest.approx([math.radians(10.0), math.radians(15.0)])
    build_scenario(out, "adaptive", mode="sampled")  # the whole config is valid
    # Keys given with --set are kept, in any order, so a key of the wrong type is still an error.
    for overrides in (["reference.type=step", "reference.phase_rad=[0.0,0.0]"],
                      ["reference.phase_rad=[0.0,0.0]", "reference.type=step"]):
        with pytest.raises(ConfigError, match=r"^reference\.phase_rad: unknown key 'phase_rad'"):
            reference_from_config(apply_overrides(cfg, overrides)["reference"])
    # An invalid type keeps every key; the type itself is reported.
    with pytest.raises(ConfigError, match=r"^reference\.type: expected one of sine, step"):
        reference_from_config(apply_overrides(cfg, ["reference.type=stair"])["reference"])


def test_set_fault_type_drops_the_old_types_keys():
    cfg = load_config(REALTIME)
    out = apply_overrides(cfg, ["fault_injector.faults.paper_bias.type=bias_step",
                                "fault_injector.faults.paper_bias.bias_v=[1.0,-2.0]"])
    group = out["fault_injector"]["faults"]["paper_bias"]
    assert set(group) == {"type", "actuators", "start_s", "bias_v"}
    (fault,) = faultset_from_config(core_section(out, "fault_injector")).faults
    assert isinstance(fault, BiasStep) and fault.start_s == 5.0 and fault.bias_v.tolist() == [1.0, -2.0]
    # a required key of the new type is still required
    with pytest.raises(ConfigError, match=r"paper_bias\.bias_v: missing; required for type bias_step"):
        switched = apply_overrides(cfg, ["fault_injector.faults.paper_bias.type=bias_step"])
        faultset_from_config(switched["fault_injector"])
    # the original file is untouched, and switching back to its type keeps its keys
    back = apply_overrides(cfg, ["fault_injector.faults.paper_bias.type=sinusoidal_bias"])
    assert back["fault_injector"] == cfg["fault_injector"]
    assert isinstance(faultset_from_config(back["fault_injector"]).faults[0], SinusoidalBias)


def test_heli_sim_with_a_switched_reference_type(tmp_path):
    bag = tmp_path / "step"
    r = subprocess.run([sys.executable, "-m", "heli_2dof.cli.main", "sim", "--config", str(REALTIME),
                        "--mode", "sampled", "--duration", "0.05", "--set", "reference.type=step", "--bag", str(bag)],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert (bag / "metadata.yaml").is_file()


# --------------------------------------------------------------------------- the nodes
@pytest.fixture
def ros():
    """An rclpy context, an executor spinning in a thread, and a client node."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    executor = SingleThreadedExecutor(context=context)
    client = rclpy.create_node("test_params_client", context=context)
    executor.add_node(client)
    stop = threading.Event()

    def spin():
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.05)

    thread = threading.Thread(target=spin, daemon=True)
    nodes = []

    class Ros:
        def __init__(self):
            self.context, self.client = context, client

        def add(self, node):
            nodes.append(node)
            executor.add_node(node)
            return node

    thread.start()
    try:
        yield Ros()
    finally:
        stop.set()
        thread.join(timeout=10)
        for n in nodes:
            n.destroy_node()
        client.destroy_node()
        rclpy.try_shutdown(context=context)


def _overrides(section: dict):
    from rclpy.parameter import Parameter

    flat = {}

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                flat[f"{prefix}{k}"] = v

    walk(section)
    return [Parameter(k, value=v) for k, v in flat.items()]


def _service_set(ros, node_name: str, name: str, value):
    """Set one parameter through the node's parameter service (as ``ros2 param set``)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    client = AsyncParameterClient(ros.client, node_name)
    assert client.wait_for_services(timeout_sec=30.0)
    for _ in range(3):  # a first call can be lost while the response path is being matched
        fut = client.set_parameters([Parameter(name, value=value)])
        deadline = time.monotonic() + 30.0
        while not fut.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        if fut.done():
            return fut.result().results[0]
    raise AssertionError(f"no answer to set {name}")


def _controller(ros, **changes):
    from heli_2dof.ros.nodes.controllers import ADAPTIVE, ControllerNode

    section = dict(load_config(REALTIME)["adaptive_controller"], **changes)
    return ControllerNode(ADAPTIVE, context=ros.context, parameter_overrides=_overrides(section))


def test_descriptors_are_generated_from_the_schema(ros):
    from rcl_interfaces.msg import ParameterType

    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ctrl = ros.add(_controller(ros))
    plant = ros.add(PlantSim(context=ros.context, parameter_overrides=_overrides(load_config(REALTIME)["plant_sim"])))
    for node, schema in ((ctrl, P.schema("adaptive_controller")), (plant, P.schema("plant_sim"))):
        for p in schema.flat():
            d = node.describe_parameter(p.name)
            assert d.read_only == (not p.tunable), p.name
            assert d.additional_constraints == p.accepts(), p.name
            assert p.description in d.description, p.name
    d = ctrl.describe_parameter("lambda")
    assert d.type == ParameterType.PARAMETER_DOUBLE and not d.dynamic_typing and not d.read_only
    assert d.floating_point_range[0].from_value == 1e-150 and d.floating_point_range[0].to_value == 1000.0
    assert ctrl.describe_parameter("k1").type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert ctrl.describe_parameter("rbf_grid_inputs").type == ParameterType.PARAMETER_INTEGER_ARRAY
    assert ctrl.describe_parameter("param_set").read_only
    d = plant.describe_parameter("delta_g")
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (-0.99, 10.0)
    d = plant.describe_parameter("wait_for_subscribers")
    assert d.type == ParameterType.PARAMETER_INTEGER
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (0, 1000)
    # integers given for doubles are converted to the declared type
    assert plant.get_parameter("encoder_counts").type_.name == "DOUBLE_ARRAY"


def test_refused_wrong_type_keeps_the_declared_type_and_value(ros):
    from rcl_interfaces.msg import ParameterType

    ctrl = ros.add(_controller(ros))
    before = ctrl.get_parameter("lambda").value
    res = _service_set(ros, "adaptive_controller", "lambda", "fast")
    assert not res.successful
    assert res.reason == "adaptive_controller.lambda: expected a number, got 'fast'"
    d = ctrl.describe_parameter("lambda")
    assert d.type == ParameterType.PARAMETER_DOUBLE, d
    assert ctrl.get_parameter("lambda").value == before
    res = _service_set(ros, "adaptive_controller", "k1", [1, 2])  # integers for doubles: accepted
    assert res.successful, res.reason
    assert ctrl.describe_parameter("k1").type == ParameterType.PARAMETER_DOUBLE_ARRAY
    assert list(ctrl.get_parameter("k1").value) == [1.0, 2.0]
    assert ctrl._pending == {"k1": [1.0, 2.0]}


def test_out_of_range_values_get_the_projects_wording(ros):
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.plant_sim import PlantSim

    ctrl = ros.add(_controller(ros))
    res = _service_set(ros, "adaptive_controller", "lambda", -1.0)
    assert not res.successful
    assert res.reason == "adaptive_controller.lambda: expected a positive number (> 0), got -1.0"
    res = _service_set(ros, "adaptive_controller", "sigma", -1.0)
    assert res.reason == "adaptive_controller.sigma: expected a non-negative number (>= 0), got -1.0"
    res = _service_set(ros, "adaptive_controller", "nussbaum_scale", 2.0)
    assert res.reason.startswith("adaptive_controller.nussbaum_scale: expected no change while the node runs")
    assert ctrl._pending == {}
    plant = ros.add(PlantSim(context=ros.context))
    res = _service_set(ros, "plant_sim", "command_timeout_s", 5000.0)
    assert res.reason == "plant_sim.command_timeout_s: expected a number in (0, 3600.0], got 5000.0"
    assert plant.command_timeout_s == 0.5
    res = _service_set(ros, "plant_sim", "command_timeout_action", "hold")
    assert res.successful and plant.command_timeout_action == "hold"
    # at start-up, too: the project's message before rclpy's range check
    with pytest.raises(ConfigError, match=r"^adaptive_controller\.lambda: expected a positive number \(> 0\), "
                                          r"got -0\.5$"):
        _controller(ros, **{"lambda": -0.5})
    with pytest.raises(ConfigError, match=r"^plant_sim\.wait_for_subscribers: expected an integer in \[0, 1000\], "
                                          r"got 5000$"):
        PlantSim(context=ros.context, parameter_overrides=[Parameter("wait_for_subscribers", value=5000)])


def test_fault_injector_nested_parameters_are_typed(ros):
    from rcl_interfaces.msg import ParameterType

    from heli_2dof.ros.nodes.fault_injector import FaultInjectorNode

    section = load_config(REALTIME)["fault_injector"]
    section["faults"]["late"] = {"type": "bias_step", "bias_v": [1, 2], "start_s": 8, "end_s": math.inf,
                                 "actuators": "yaw"}
    node = ros.add(FaultInjectorNode(context=ros.context, parameter_overrides=_overrides(section)))
    assert [f.name for f in node.faults.faults] == ["late", "paper_bias"]
    d = node.describe_parameter("faults.late.start_s")
    assert d.type == ParameterType.PARAMETER_DOUBLE and d.read_only
    assert d.additional_constraints == "a finite number >= 0"
    assert node.get_parameter("faults.late.start_s").value == 8.0
    assert list(node.get_parameter("faults.late.bias_v").value) == [1.0, 2.0]
    assert list(node.get_parameter("faults.late.actuators").value) == ["yaw"]
    res = _service_set(ros, "fault_injector", "faults.late.start_s", 1.0)
    assert not res.successful and res.reason.startswith("fault_injector.faults.late.start_s: expected no change")
    with pytest.raises(ConfigError, match=r"^fault_injector\.faults\.x\.rho: missing; required"):
        FaultInjectorNode(context=ros.context, parameter_overrides=_overrides(
            {"faults": {"x": {"type": "loss_of_effectiveness"}}}))


def test_reference_node_declares_its_types_defaults(ros):
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.reference import ReferenceNode

    node = ros.add(ReferenceNode(context=ros.context, parameter_overrides=[Parameter("type", value="multisine")]))
    assert node.reference.kind == "multisine"
    assert list(node.get_parameter("amplitude_deg").value) == [4.0, 6.0]  # multisine's, not sine's
    assert list(node.get_parameter("frequencies_rad_s").value) == [0.5, 1.0, 2.0]
    (res,) = node.set_parameters([Parameter("type", value="sine")])  # the public API: the schema too
    assert not res.successful and res.reason.startswith("reference.type: expected no change")
    with pytest.raises(ConfigError, match=r"^reference\.frequency_rad_s: unknown key 'frequency_rad_s'"):
        ReferenceNode(context=ros.context, parameter_overrides=[Parameter("type", value="step"),
                                                                Parameter("frequency_rad_s", value=[1.0, 1.0])])


def test_empty_list_parameters_keep_their_array_type(ros, tmp_path):
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.parameters import SchemaNode

    class Node(SchemaNode):
        def __init__(self, **kwargs):
            super().__init__("test_params_lists", **kwargs)
            self.values = self.declare_schema("s", (
                Param("names", "strs", [], "names"),
                Param("more", "strs", [], "names"),
                Param("gains", FLOATS, [1.0], "gains", tunable=True),
            ))

    node = ros.add(Node(context=ros.context, parameter_overrides=[Parameter("more", value=["a", "b"])]))
    assert node.values == {"names": [], "more": ["a", "b"], "gains": [1.0]}
    for name in ("names", "more"):
        assert node.describe_parameter(name).type == ParameterType.PARAMETER_STRING_ARRAY
    (res,) = node.set_parameters([Parameter("gains", value=[2, 3])])
    assert res.successful, res.reason
    assert node.describe_parameter("gains").type == ParameterType.PARAMETER_DOUBLE_ARRAY
    (res,) = node.set_parameters([Parameter("gains", value=[])])
    assert not res.successful and res.reason == "s.gains: expected a list of finite numbers, got 0 value(s): []"


def test_use_sim_time_cannot_change_while_the_node_runs(ros):
    """The stamps of a node's statuses and the recorder's bag follow the clock chosen at start-up."""
    from rclpy.parameter import Parameter

    from heli_2dof.ros.nodes.reference import ReferenceNode

    node = ros.add(ReferenceNode(context=ros.context, parameter_overrides=[Parameter("use_sim_time", value=True)]))
    (res,) = node.set_parameters([Parameter("use_sim_time", value=False)])
    assert not res.successful and res.reason.startswith("use_sim_time: expected no change while the node runs")
    assert node.get_parameter("use_sim_time").value is True and node.get_clock().ros_time_is_active
    res = _service_set(ros, node.get_name(), "use_sim_time", False)  # as `ros2 param set`
    assert not res.successful and "expected no change" in res.reason
    (res,) = node.set_parameters([Parameter("use_sim_time", value=True)])  # the same value: no change
    assert res.successful


def test_ros_params_files_are_found_in_every_ros_args_section():
    from heli_2dof.contract.params import ros_args_params_files

    assert ros_args_params_files(["plant_sim", "--ros-args", "--params-file", "a.yaml", "-p", "x:=1", "--",
                             "--params-file", "not_ros.yaml", "--ros-args", "--params-file", "b.yaml"]) == [
        "a.yaml", "b.yaml"]
    assert ros_args_params_files(["plant_sim", "--params-file", "a.yaml"]) == []


@pytest.mark.parametrize("exe", ["plant_sim", "container"])
def test_a_node_refuses_a_params_file_with_a_key_twice(tmp_path, exe):
    """rcl merges repeated node sections and keeps the last of repeated parameters silently;
    the node refuses such a file before rclpy starts: one line naming the key and both
    lines, exit 2."""
    import os

    from heli_2dof.ros.launcher import node_command

    pfile = tmp_path / "params.yaml"
    pfile.write_text("plant_sim:\n  ros__parameters:\n    delta_g: 0.1\n    delta_g: 5.0\n")
    cmd = node_command("plant_sim") if exe == "plant_sim" else node_command("", ["plant_sim"])
    r = subprocess.run(cmd + ["--ros-args", "--params-file", str(pfile)], capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert lines[0] == (f"error: --params-file {str(pfile)!r}: duplicate key 'plant_sim.ros__parameters.delta_g' "
                        f"at {pfile}:4 (first at {pfile}:3)")
# --------------------------------------------------------------------------- namespaces
@pytest.mark.parametrize("pattern, fqn, applies", [
    ("plant_sim", "/plant_sim", True), ("plant_sim", "/rig1/plant_sim", False),
    ("/plant_sim", "/plant_sim", True), ("/rig1/plant_sim", "/rig1/plant_sim", True),
    ("/rig1/plant_sim", "/rig2/plant_sim", False), ("/**/plant_sim", "/plant_sim", True),
    ("/**/plant_sim", "/a/b/plant_sim", True), ("/**/plant_sim", "/rig1/reference", False),
    ("/**", "/rig1/plant_sim", True), ("/rig1/*", "/rig1/plant_sim", True), ("/*", "/rig1/plant_sim", False),
])
def test_section_names_match_as_rcl_matches_them(pattern, fqn, applies):
    assert P.name_matches(pattern, fqn) is applies


def test_shipped_configs_apply_under_any_namespace():
    """``plant_sim:`` sections applied to /plant_sim only: under a namespace the nodes ran on
    their defaults without a word (physics_rate_hz 10000 instead of the file's 1000)."""
    for ns in ("/", "/rig1", "/lab/rig2"):
        cfg = load_config(REALTIME, ns)
        assert cfg["plant_sim"]["physics_rate_hz"] == 1000.0 and cfg["fault_injector"]["faults"], ns
    data = yaml.safe_load(REALTIME.read_text())
    for name, _section in P.file_sections(data, str(REALTIME)):
        assert P.name_matches(name, "/rig1/" + name.rsplit("/", 1)[-1]), name


def test_config_sections_in_every_form_rcl_accepts(tmp_path):
    path = tmp_path / "forms.yaml"
    path.write_text(yaml.safe_dump({
        "/**": {"ros__parameters": {"use_sim_time": True}},
        "/**/plant_sim": {"ros__parameters": {"seed": 1, "omega": [1.0, 1.0]}},
        "rig1": {"plant_sim": {"ros__parameters": {"seed": 2}}},   # nested namespace
        "/rig2/plant_sim": {"ros__parameters": {"seed": 3}},
    }, sort_keys=False))
    assert load_config(path)["plant_sim"] == {"use_sim_time": True, "seed": 1, "omega": [1.0, 1.0]}
    assert load_config(path, "/rig1")["plant_sim"]["seed"] == 2
    assert load_config(path, "/rig2")["plant_sim"]["seed"] == 3
    assert load_config(path, "/rig1")["reference"] == {"use_sim_time": True}
    only = tmp_path / "only_rig2.yaml"
    only.write_text(yaml.safe_dump({"/rig2/plant_sim": {"ros__parameters": {"seed": 3}}}))
    with pytest.raises(ConfigError, match=r"no section applies to /rig1/plant_sim .*/rig2/plant_sim.*"
                                          r"/rig1/plant_sim, /\*\*/plant_sim, /\*\*"):
        load_config(only, "/rig1")
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"/**/plant_simm": {"ros__parameters": {"seed": 3}}}))
    with pytest.raises(ConfigError, match="unknown node '/\\*\\*/plant_simm'"):
        load_config(bad)


def test_ros_args_params_files():
    argv = ["plant_sim", "--x", "--params-file", "no", "--ros-args", "--params-file", "a.yaml", "-r", "__ns:=/r",
            "--", "--params-file", "no", "--ros-args", "--params-file=b.yaml"]
    assert P.ros_args_params_files(argv) == ["a.yaml", "b.yaml"]


def test_namespaced_node_reads_the_shipped_config(tmp_path):
    """``ros2 run heli_2dof plant_sim --ros-args --params-file config/realtime.yaml -r __ns:=/rig1``."""
    code = ("import sys, rclpy\n"
            "from heli_2dof.ros.nodes.plant_sim import PlantSim\n"
            "rclpy.init(args=sys.argv)\n"
            "n = PlantSim()\n"
            "print(n.get_fully_qualified_name(), n.get_parameter('physics_rate_hz').value,\n"
            "      list(n.get_parameter('delta_f').value))\n")
    r = subprocess.run([sys.executable, "-c", code, "--ros-args", "--params-file", str(REALTIME), "-r",
                        "__ns:=/rig1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["/rig1/plant_sim", "1000.0", "[0.1,", "0.1]"], r.stdout


def test_a_node_with_no_section_in_its_params_file_refuses_to_start(tmp_path):
    """A file whose sections are for other names: the node exits 2 naming the file and the
    names it looked for, instead of starting on its defaults."""
    from heli_2dof.ros.launcher import node_command

    path = tmp_path / "rig2.yaml"
    path.write_text(yaml.safe_dump({"/rig2/plant_sim": {"ros__parameters": {"seed": 3}}}))
    for exe, fqn in (("plant_sim", "/rig1/plant_sim"), ("recorder", "/rig1/recorder")):
        bag = ["-p", f"bag:={tmp_path / 'never'}"] if exe == "recorder" else []
        r = subprocess.run(node_command(exe) + ["--ros-args", "--params-file", str(path), "-r", "__ns:=/rig1", *bag],
                           capture_output=True, text=True, timeout=300)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1, (exe, r.stderr)
        assert str(path) in lines[0] and f"looked for {fqn}, /**/{exe}, /**" in lines[0], lines
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "never").exists()  # the recorder refused before it made its bag
