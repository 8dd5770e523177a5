"""Launch the heli_2dof node graph (docs/design.md section 5) with a full ROS 2 Jazzy install.

    ros2 launch heli_2dof heli.launch.py bag:=out/run1
    ros2 launch heli_2dof heli.launch.py mode:=realtime rate:=500 bag:=out/rt500
    ros2 launch heli_2dof heli.launch.py controller:=lqr_controller config:=/abs/path/my.yaml bag:=out/lqr
    ros2 launch heli_2dof heli.launch.py compose:=none bag:=out/separate   # one process per node
    ros2 launch heli_2dof heli.launch.py namespace:=rig1 bag:=out/rig1     # the graph under /rig1

Launch arguments:

* ``bag`` (required): the bag directory the recorder writes (relative to the working directory);
* ``config``: a file name in the package's ``share/heli_2dof/config`` (default
  ``realtime.yaml``, the sampled-data design) or an absolute path;
* ``controller``: adaptive_controller | lqr_controller (its law or variant comes from the config);
* ``mode``: lockstep (default; deterministic) | realtime (paced by the wall clock, armed first);
* ``rate``: control rate in Hz ('' = the config's ``plant_sim.control_rate_hz``);
* ``duration``: run length in s ('' = the config's ``plant_sim.duration_s``);
* ``compose``: loop (default: plant_sim, reference, fault_injector and the controller in one
  ``heli_container`` process, the recorder alone) | none (one process per node) | all;
* ``rt_priority``: SCHED_FIFO priority of the loop's processes (default 0: normal scheduling);
* ``namespace``: the namespace of every node, topic and service (default '': the root, or the
  namespace of an enclosing ``PushRosNamespace``); the bag has the contract's topic names;
* ``plant``: sim (default: ``plant_sim``) | rig (the ``rig_driver`` on its card, in plant_sim's
  place and under its name, with the config's ``rig_driver`` keys; disarmed, 0 V, until
  ``/plant_sim/arm`` is called: docs/rig.md);
* ``arm``: false (default) | true (with ``plant:=rig``: ``heli_start`` arms the driver after the start);
* ``exit_at_end``: true (default) ends the launch when the run ends (every run has a duration:
  ``duration`` or the config's ``plant_sim.duration_s``); false keeps the nodes up after the
  run until Ctrl-C.

The launch ends with a non-zero status when any of its processes exits with an error (the
recorder refusing an existing bag, a node refusing its parameters) or the run does not
complete: the first such exit shuts the launch down and names the process.

Every node reads the same parameters as under ``heli run``: the file is built by
:func:`heli_2dof.ros.launcher.node_params` from the config and the arguments, so the two ways of
starting the graph run the same graph.  That file is ``heli_params.yaml`` in the launch's own log
directory (``launch.logging.launch_config.log_dir``, under ``$ROS_LOG_DIR`` or ``~/.ros/log``),
next to its launch.log: nothing is left in the temporary directory.  Start-up has ``heli run``'s handshake: the plant is
launched with ``autostart: false`` and the ``heli_start`` executable calls ``/plant_sim/start``
once every node is discovered on every loop topic, so the bag holds the run from sample 0;
with ``exit_at_end`` it waits for the end of the run and exits, and the launch shuts down
(SIGINT to every node: each closes, the recorder once the final status is in the bag).
Ctrl-C (SIGINT to the process group, then launch's own SIGINT) ends every node with status 0
and leaves a complete bag.

The ``launch`` and ``launch_ros`` packages come with a ROS 2 install (they are not in this
project's virtual environment), so they are imported inside
:func:`generate_launch_description` only, as is the package's controller list
(:data:`heli_2dof.registry.CONTROLLER_NODES`).  Without ``ros2`` use ``heli run``.
"""

MODES = ("lockstep", "realtime")
COMPOSE = ("loop", "none", "all")
BOOLS = ("true", "false")
PLANTS = ("sim", "rig")
STARTER = "heli_start"
STARTER_TIMEOUT_S = 300


def on_process_exit(executable: str, returncode: int, exit_at_end: bool) -> str:
    """What the launch does when one of its processes exits: ``fail`` (a non-zero status:
    the launch shuts down and exits non-zero), ``end`` (heli_start saw the run complete and
    ``exit_at_end``: the launch shuts down), or '' (nothing: the launch is already ending)."""
    if returncode != 0:
        return "fail"
    return "end" if executable == STARTER and exit_at_end else ""


def number(values: dict, key: str, kind=float, low: float | None = None):
    """Launch argument ``key`` as a ``kind`` (None when empty); ValueError naming the argument
    and what it accepts (launch prints it as one line)."""
    text = (values.get(key) or "").strip()
    if not text:
        return None
    what = "an integer" if kind is int else "a number"
    try:
        x = kind(text)
    except ValueError:
        x = None
    if x is None or x != x or x in (float("inf"), float("-inf")) or (low is not None and x < low):
        bound = f" >= {low:g}" if low is not None else ""
        raise ValueError(f"{key}:={text}: expected {what}{bound}") from None
    return x


def graph_actions(values: dict, share_config: str, node_action, params_dir: str) -> list:
    """The processes of the graph for the launch arguments ``values`` (plain strings).

    ``node_action(executable, params_file, arguments)`` makes one launch action; kept apart
    from launch_ros so that the tests can start the same processes the way launch does.
    The nodes' parameter file is written as ``heli_params.yaml`` in ``params_dir``, the
    launch's own log directory (next to its launch.log), so a launch leaves nothing in the
    temporary directory and the parameters a run used stay with its logs.
    The params file's sections are ``/**/<node>`` (:func:`heli_2dof.ros.launcher.params_text`):
    they apply under any namespace.
    """
    import os
    from pathlib import Path

    from heli_2dof.registry import CONTROLLER_NODES
    from heli_2dof.ros.launcher import controller_of, node_params, params_text, process_plan, rename_args
    from heli_2dof.sim.config import load_config
    from heli_2dof.sim.scenario import build_scenario

    config = values.get("config") or "realtime.yaml"
    path = Path(config) if os.path.isabs(config) else Path(share_config) / config
    cfg = load_config(path, "/" + (values.get("namespace") or "").strip("/"))
    ctrl_node = values.get("controller") or CONTROLLER_NODES[0]
    if ctrl_node not in CONTROLLER_NODES:
        raise ValueError(f"controller: expected one of {'|'.join(CONTROLLER_NODES)}, got {ctrl_node!r}")
    mode = values.get("mode") or "lockstep"
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {'|'.join(MODES)}, got {mode!r}")
    compose = values.get("compose") or "loop"
    rate = number(values, "rate")
    duration = number(values, "duration")
    plant = values.get("plant") or "sim"
    if plant not in PLANTS:
        raise ValueError(f"plant: expected one of {'|'.join(PLANTS)}, got {plant!r}")
    exit_at_end = (values.get("exit_at_end") or "true").lower()
    arm = (values.get("arm") or "false").lower()
    if arm not in BOOLS or (arm == "true" and plant != "rig"):
        raise ValueError(f"arm: expected true only with plant:=rig, or false; got {arm!r}")
    if exit_at_end not in BOOLS:
        raise ValueError(f"exit_at_end: expected true|false, got {exit_at_end!r}")
    controller = controller_of(cfg, ctrl_node)
    scn = build_scenario(cfg, controller, mode="sampled", rate_hz=rate, duration_s=duration)  # validates
    priority = number(values, "rt_priority", int, low=0)
    realtime = {"rt_priority": priority} if priority is not None else {}
    bag = Path(values["bag"]).resolve()
    params = node_params(cfg, controller, mode=mode, rate_hz=scn.plant.control_rate_hz, duration_s=scn.duration_s,
                         bag=bag, overwrite=False, realtime=realtime, rig=plant == "rig")
    params_file = Path(params_dir) / "heli_params.yaml"
    params_file.write_text(params_text(params))
    actions = []
    for name, nodes in process_plan(ctrl_node, compose, rig=plant == "rig"):
        if nodes:  # the rig driver composed under plant_sim's name (a node-specific remapping)
            actions.append(node_action("heli_container", str(params_file), ["--nodes", ",".join(nodes)],
                                       rename_args(name, nodes)))
        else:
            actions.append(node_action(name, str(params_file), []))
    # The death of any process ends the launch at once (the OnProcessExit rule), so heli_start's
    # timeout only bounds a slow start: a first start compiles the numerical kernels.
    actions.append(node_action(STARTER, None, ["--controller", ctrl_node, "--timeout", str(STARTER_TIMEOUT_S)]
                               + (["--wait-for-end"] if exit_at_end == "true" else [])
                               + (["--arm"] if arm == "true" else [])))
    return actions


def generate_launch_description():
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.logging import launch_config
    from launch_ros.actions import Node
    from launch_ros.substitutions import FindPackageShare

    from heli_2dof.ros.launcher import RENAMED  # the rig driver runs under plant_sim's name

    from heli_2dof.registry import CONTROLLER_NODES  # the installed package's controller nodes

    def build(context):
        values = {k: context.launch_configurations.get(k, "") for k in
                  ("config", "controller", "bag", "mode", "rate", "duration", "compose", "rt_priority",
                   "namespace", "exit_at_end", "plant", "arm")}
        namespace = values["namespace"].strip().strip("/")
        executables = {}

        def node_action(executable, params_file, arguments, ros_arguments=()):
            action = Node(package="heli_2dof", executable=executable, output="screen", emulate_tty=True,
                          arguments=arguments, parameters=[params_file] if params_file else [],
                          ros_arguments=list(ros_arguments) or None,
                          sigterm_timeout="15", sigkill_timeout="20", **({"namespace": namespace} if namespace else {}),
                          **({"name": RENAMED[executable]} if executable in RENAMED else {}))
            executables[id(action)] = executable
            return action

        share = FindPackageShare("heli_2dof").perform(context)
        actions = graph_actions(values, f"{share}/config", node_action, launch_config.log_dir)
        exit_at_end = (values["exit_at_end"] or "true").lower() == "true"

        failed = []

        def on_exit(event, _context):
            what = on_process_exit(executables.get(id(event.action), ""), event.returncode, exit_at_end)
            if what == "fail" and not failed:  # an exception in a handler: launch shuts down and exits 1
                failed.append(event.process_name)  # the first failure is named; the launch is ending
                raise RuntimeError(f"heli_2dof: {event.process_name} exited with status {event.returncode}; "
                                   "shutting the launch down")
            if what == "end":
                return [EmitEvent(event=Shutdown(reason="heli_2dof: the run ended"))]
            return None

        return [*actions, RegisterEventHandler(OnProcessExit(on_exit=on_exit))]

    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="realtime.yaml",
                              description="parameter file: a name in share/heli_2dof/config or an absolute path"),
        DeclareLaunchArgument("controller", default_value=CONTROLLER_NODES[0], choices=list(CONTROLLER_NODES),
                              description="which controller node to run"),
        DeclareLaunchArgument("bag", description="bag directory the recorder writes (must not exist or be empty)"),
        DeclareLaunchArgument("mode", default_value="lockstep", choices=list(MODES),
                              description="lockstep (deterministic) or realtime (wall-clock paced, armed first)"),
        DeclareLaunchArgument("rate", default_value="", description="control rate in Hz ('' = the config's)"),
        DeclareLaunchArgument("duration", default_value="", description="run length in s ('' = the config's)"),
        DeclareLaunchArgument("compose", default_value="loop", choices=list(COMPOSE),
                              description="loop: the loop's nodes in one process; none: one per node; all: one"),
        DeclareLaunchArgument("rt_priority", default_value="0",
                              description="SCHED_FIFO priority of the loop's processes (0 = normal)"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of the graph's nodes, topics and services ('' = the root)"),
        DeclareLaunchArgument("plant", default_value="sim", choices=list(PLANTS),
                              description="sim: plant_sim; rig: the rig driver on its card (docs/rig.md), disarmed "
                                          "until /plant_sim/arm is called"),
        DeclareLaunchArgument("arm", default_value="false", choices=list(BOOLS),
                              description="with plant:=rig: arm the driver after the start (false: call "
                                          "/plant_sim/arm yourself)"),
        DeclareLaunchArgument("exit_at_end", default_value="true", choices=list(BOOLS),
                              description="true: the launch ends when the run ends; false: the nodes stay up"),
        OpaqueFunction(function=build),
    ])
