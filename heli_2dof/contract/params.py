"""The parameters of every node: each node section's schema, and ``docs/parameters.md`` from it.

A node's section (``<node>: ros__parameters:`` of a config file) is:

* ``core``: the schema of the maths the node runs, defined next to that maths
  (:data:`heli_sim.plant.PLANT_SCHEMA`, :data:`heli_controller.adaptive.ADAPTIVE_SCHEMA`,
  :data:`heli_controller.lqr.LQR_SCHEMA`, :data:`heli_reference.references.REFERENCE_SCHEMA`,
  :data:`heli_faults.faults.FAULT_SCHEMA` for each ``faults.<name>`` group);
* ``run``: keys that ``heli sim`` reads besides the core (``plant_sim.duration_s``, the
  controllers' ``param_set``);
* ``node``: keys that only the node reads (timing, safety, lifecycle, the recorder's bag);
  ``heli sim`` ignores them.

Everything else is generated from these definitions (heli_common.schema): the core's
``*_from_config`` parsing, the nodes' declarations and ``ParameterDescriptor`` s and their
runtime validation (:mod:`heli_2dof.ros.nodes.parameters`), and ``docs/parameters.md``::

    python -m heli_2dof.contract.params            # print docs/parameters.md
    python -m heli_2dof.contract.params --write    # write it
    python -m heli_2dof.contract.params --check    # exit 1 if the committed file differs

This module imports no rclpy.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from heli_2dof.contract import topics as tp
from heli_2dof.contract.live import DEFAULT_HOST, DEFAULT_PORT
from heli_2dof.contract.realtime import REALTIME_PARAMS
from heli_bag.reader import MAX_CHUNK_MB, MAX_CHUNK_MB_RANGE
from heli_common.errors import ConfigError
from heli_common.validate import as_int
from heli_common.schema import BOOL, CHOICE, FLOAT, INT, STR, STRS, Param, Section, Variants
from heli_controller.adaptive import ADAPTIVE_SCHEMA
from heli_controller.lqr import LQR_SCHEMA
from heli_faults.faults import FAULT_SCHEMA
from heli_reference.references import REFERENCE_SCHEMA
from heli_rig.config import RIG_PARAMS
from heli_sim.params import PARAM_SETS
from heli_sim.plant import PLANT_SCHEMA

#: Parameters rclpy declares on every node itself; a section may set them, the core ignores them.
ROS_BUILTIN_PARAMS = ("use_sim_time", "start_type_description_service")


@dataclass(frozen=True)
class NodeSchema:
    """One node section: the core schema it runs, and the keys of ``heli sim`` and the node."""

    name: str
    core: Section | Variants | None
    run: tuple[Param, ...] = ()
    node: tuple[Param, ...] = ()
    #: For a core of nested groups (fault_injector): the group prefix, ``faults``.
    groups: str = ""
    description: str = ""

    def flat(self) -> tuple[Param, ...]:
        """The parameters the node declares under their own names (nested groups excluded)."""
        core: tuple[Param, ...] = ()
        if isinstance(self.core, Section):
            core = self.core.params
        elif isinstance(self.core, Variants) and not self.groups:
            core = self.core.union()
        return (*core, *self.run, *self.node)

    def param(self, name: str) -> Param | None:
        """The definition of a declared name (``faults.<group>.<key>`` for nested groups)."""
        for p in self.flat():
            if p.name == name:
                return p
        if self.groups and name.startswith(self.groups + "."):
            parts = name.split(".")
            if len(parts) == 3 and isinstance(self.core, Variants):
                return self.core.param(parts[2])
        return None

    def node_keys(self) -> tuple[str, ...]:
        """Keys that only the node reads (its own and rclpy's): what ``heli sim`` drops."""
        return (*ROS_BUILTIN_PARAMS, *(p.name for p in self.node))

    def variants_at(self, path: tuple[str, ...]) -> Variants | None:
        """The :class:`Variants` whose group sits at ``path`` in the section (``()`` for the
        reference, ``("faults", <name>)`` for a fault), else None."""
        if not isinstance(self.core, Variants):
            return None
        if not self.groups and path == ():
            return self.core
        if self.groups and len(path) == 2 and path[0] == self.groups:
            return self.core
        return None


def _positive_rate(default: float, what: str) -> Param:
    return Param("control_rate_hz", FLOAT, default, what, unit="Hz", positive=True, high=1e6)


_STATE_TIMEOUT = Param("state_timeout_s", FLOAT, 0.5, "0 V when the newest reference (wall time since receipt, or "
                       "its stamp behind the state's) or the newest state is older than this", unit="s",
                       positive=True)
#: Every node of heli run's graph: refuse runtime changes (docs/nodes.md, "Runtime parameter changes").
FROZEN = Param("frozen_params", BOOL, False, "refuse every runtime parameter change while the node runs; each "
               "refusal is answered with the reason and reported on /diagnostics (heli run --frozen-params)")
_CONTROLLER_NODE = (
    _positive_rate(1000.0, "control rate: sample k has the stamp k * round(1e9 / rate) ns; also the period of "
                   "the discrete-time design"),
    _STATE_TIMEOUT,
    *REALTIME_PARAMS,
    FROZEN,
)
#: Arming of the real-time loop (docs/nodes.md, "Arming"): sample 0 is published again every
#: period, the plant at rest, until ``arm_samples`` consecutive commands for it have arrived
#: within one period each; only then does the plant step.
ARMING_PARAMS = (
    Param("arm_samples", INT, 50, "real time: consecutive periods in which the command for sample 0 must come back "
          "before the loop engages (the plant holds at rest meanwhile); 0 = engage at once", low=0, high=100000),
    Param("arm_timeout_s", FLOAT, 30.0, "real time: wall time allowed for arming; then the run ends "
          "(arming_timeout)", unit="s", positive=True, high=3600.0),
)


def _param_set(what: str) -> Param:
    return Param("param_set", CHOICE, "paper", what, choices=tuple(PARAM_SETS),
                 default_text="paper (heli sim: the plant's param_set)")


def _parse_bag(key: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ConfigError(f"{key}: expected a bag directory path, got {value!r}")
    return value


#: The topics the live view serves by default: every topic of the contract but /clock (a panel's
#: time axis is the messages' log time, their sample time).
LIVE_TOPICS = tuple(t for t in tp.TYPES if t != tp.CLOCK)


def _parse_topics(key: str, value: Any) -> list[str]:
    if isinstance(value, str) or not isinstance(value, list) or not value or not all(isinstance(t, str) for t in value):
        raise ConfigError(f"{key}: expected a non-empty list of topic names, got {value!r}")
    unknown = [t for t in value if t not in tp.TYPES]
    if unknown:
        raise ConfigError(f"{key}: unknown topic {unknown[0]!r}; valid topics are: {', '.join(tp.TYPES)}")
    return list(dict.fromkeys(value))


#: The nodes whose parameters the live view may serve: the graph's own, either controller
#: (docs/nodes.md, "Live view"; ``heli_2dof.ros.trust.GRAPH_NODES`` but the replay and the live view).
PARAMETER_NODES = ("plant_sim", "reference", "fault_injector", "adaptive_controller", "lqr_controller", "recorder")


def _parse_parameter_nodes(key: str, value: Any) -> list[str]:
    if isinstance(value, str) or not isinstance(value, list) or not all(isinstance(n, str) for n in value):
        raise ConfigError(f"{key}: expected a list of node names, got {value!r}")
    unknown = [n for n in value if n not in PARAMETER_NODES]
    if unknown:
        raise ConfigError(f"{key}: {unknown[0]!r} is not one of the graph's nodes: {', '.join(PARAMETER_NODES)}")
    return list(dict.fromkeys(value))


COMPRESSIONS = ("zstd", "lz4", "none")
#: Default of ``plant_sim.command_limit_v``: far beyond any command of the project's controllers,
#: even diverging ones (the paper's gains sampled at 1 kHz peak at 1.6e6 V before the state
#: bounds stop the run), and far below the magnitudes that overflow one integration step (a
#: 1e300 V command made the state NaN).  A deployment sets it to its amplifier range (24 V /
#: 15 V on the Quanser rig).
COMMAND_LIMIT_V = 1e9
MODES = ("lockstep", "realtime")
#: The recorder publishes its progress every this many samples (read by the recorder and by plant_sim's recorder_window).
RECORDED_EVERY = 50


def _parse_recorder_window(key: str, value) -> int:
    n = as_int(key, value, low=0, high=1_000_000)
    if 0 < n <= RECORDED_EVERY:
        raise ConfigError(f"{key}: expected 0, or an integer in [{RECORDED_EVERY + 1}, 1000000] (the recorder "
                          f"reports its progress every {RECORDED_EVERY} samples), got {n}")
    return n
TIMEOUT_ACTIONS = ("zero", "hold")

_DURATION = Param("duration_s", FLOAT, 20.0, "run length: n = round(duration_s / h) samples", unit="s",
                  positive=True, high=1e5)
#: The node keys of plant_sim; the rig driver has them too (it takes plant_sim's place).
_PLANT_NODE = (
    Param("mode", CHOICE, "lockstep", "lockstep (deterministic, waits for each command) or realtime "
          "(wall-clock paced)", choices=MODES),
    Param("real_time_factor", FLOAT, 1.0, "realtime mode: pace at control_rate_hz * real_time_factor",
          positive=True, high=1000.0),
    Param("command_timeout_s", FLOAT, 0.5, "wall time without a new applied command after which "
          "command_timeout_action applies", unit="s", positive=True, high=3600.0, tunable=True),
    Param("command_timeout_action", CHOICE, "zero", "on a command timeout: zero (0 V) or hold (the last "
          "command)", choices=TIMEOUT_ACTIONS, tunable=True),
    Param("autostart", BOOL, True, "start when wait_for_subscribers subscribers and an input publisher "
          "are seen"),
    Param("wait_for_subscribers", INT, 1, "autostart: subscribers needed on the state topic", low=0,
          high=1000),
    Param("publish_clock", BOOL, True, "publish /clock (sim time t_k) with every sample"),
    Param("run_label", STR, "", "controller name reported in the heli/run status ('' = not reported)",
          tunable=True),
    Param("run_id", STR, "", "id of the run, reported in the heli/run status ('' = not reported); heli "
          "run sets a random one and accepts only the status that carries it"),
    Param("command_limit_v", FLOAT, COMMAND_LIMIT_V, "largest |applied voltage| accepted per channel; a "
          "command beyond it is refused and counted (commands_over_limit), never applied", unit="V",
          positive=True, high=1e12),
    Param("recorder_window", INT, 0, "lockstep: publish the next sample only while the recorder's "
          "progress (recorder/recorded: the newest sample it holds on every recorded per-sample topic, "
          f"sent every {RECORDED_EVERY} samples) is at most this many samples behind; 0 = do not wait for "
          "a recorder", parser=_parse_recorder_window,
          accepts_text=f"0, or an integer in [{RECORDED_EVERY + 1}, 1000000]"),
    # Real time watches itself (docs/nodes.md, "Real-time bounds").
    Param("stall_limit_s", FLOAT, 1.0, "realtime: a step that runs more than this much wall time after "
          "its due time (the process was stopped or starved) ends the run as stalled, an error", unit="s",
          positive=True, high=3600.0),
    Param("warn_skipped_periods", INT, 0, "realtime: a completed run with more skipped_periods than this "
          "(the plant fell behind the wall clock) is reported at level WARN with the counts", low=0),
    Param("warn_command_timeouts", INT, 0, "a completed run with more command_timeouts than this (steps "
          "taken without a new command) is reported at level WARN with the counts", low=0),
    *ARMING_PARAMS,
    *REALTIME_PARAMS,
    FROZEN,
)

SCHEMAS: dict[str, NodeSchema] = {s.name: s for s in (
    NodeSchema(
        "plant_sim", PLANT_SCHEMA,
        run=(_DURATION,),
        node=_PLANT_NODE,
        description="the simulated helicopter (`plant_sim` node; `heli sim` in process)",
    ),
    NodeSchema("rig_driver", PLANT_SCHEMA, run=(_DURATION,), node=(*_PLANT_NODE, *RIG_PARAMS),
               description="the rig driver (`rig_driver` node, `heli run --rig`): plant_sim's place and topics on a "
                           "card (docs/rig.md). The model keys drive the emulated card; the encoder, rate, amplifier "
                           "and stop keys and initial_state (the rest pose) describe the rig"),
    NodeSchema("reference", REFERENCE_SCHEMA, node=(
        Param("preview", BOOL, True, "with each /clock, also publish the reference of the next sample (the clock's "
              "stamp plus the shortest step seen between two clocks), so that the controller holds it before the "
              "plant's state arrives; false = only the reference at the clock's own stamp"),
        *REALTIME_PARAMS,
        FROZEN,
    ),
               description="the reference generator (`reference` node). Keys of other types than `type` are "
                           "an error; each type has its own defaults"),
    NodeSchema("fault_injector", FAULT_SCHEMA, groups="faults", node=(*REALTIME_PARAMS, FROZEN),
               description="the actuator faults (`fault_injector` node): one nested group "
                           "`faults.<name>.<key>` per fault (<name>: letters, digits, _); no group = no fault"),
    NodeSchema("adaptive_controller", ADAPTIVE_SCHEMA,
               run=(_param_set("nominal model (F, G) the controller knows"),), node=_CONTROLLER_NODE,
               description="the adaptive controller (`adaptive_controller` node; `--controller adaptive|"
                           "conventional`)"),
    NodeSchema("lqr_controller", LQR_SCHEMA,
               run=(_param_set("nominal model the design linearises"),), node=_CONTROLLER_NODE,
               description="the LQR baselines (`lqr_controller` node; `--controller lqr|lqr_i`)"),
    NodeSchema("recorder", None, node=(
        Param("bag", STR, "", "bag directory to write (rosbag2, MCAP storage)", parser=_parse_bag, required=True,
              accepts_text="a directory path; it must not exist or be empty unless overwrite is true"),
        Param("topics", STRS, list(tp.TYPES), "topics to record (names of the topic contract)",
              parser=_parse_topics, accepts_text="a non-empty subset of: " + ", ".join(tp.TYPES),
              default_text="every topic of the contract"),
        Param("flush_period_s", FLOAT, 1.0, "flush the bag to disk at least once per this span of log time",
              unit="s (data time)", positive=True),
        Param("compression", CHOICE, "zstd", "MCAP chunk compression", choices=COMPRESSIONS),
        Param("overwrite", BOOL, False, "replace an existing bag at `bag`"),
        Param("foreign_publishers", CHOICE, "stop", "a recorded topic with a matched publisher outside the graph "
              "(more than its one writer; on /diagnostics, one not of a graph node): `stop` records nothing from "
              "then on and marks the bag untrusted (custom_data `trust`), `record` writes whatever arrives "
              "(custom_data `trust: unchecked`)", choices=("stop", "record")),
        # Loss accounting and the end of a recording (docs/bags.md, "Losses").
        Param("control_rate_hz", FLOAT, 0.0, "the loop's sample rate: on a per-sample topic, a stamp more than one "
              "period after the previous one counts the samples in between as missing (gaps_<topic>); 0 = gaps "
              "not counted", unit="Hz", nonnegative=True, high=1e6),
        Param("stop_grace_s", FLOAT, 3.0, "after SIGINT/SIGTERM, keep recording up to this long until the run's "
              "final heli/run status is in the bag", unit="s (wall)", nonnegative=True, high=60.0),
        *REALTIME_PARAMS,
        FROZEN,
    ), description="the bag recorder (`recorder` node only; `heli sim` writes its bag itself)"),
    NodeSchema("live_view", None, node=(
        Param("host", STR, DEFAULT_HOST, "address the Foxglove WebSocket server binds to",
              accepts_text="a loopback address (127.0.0.0/8, ::1, localhost); any other IP address only with "
              "allow_remote"),
        Param("port", INT, DEFAULT_PORT, "TCP port of the Foxglove WebSocket server; 0 = any free port (logged)",
              low=0, high=65535),
        Param("allow_remote", BOOL, False, "allow a host other than loopback (docs/security.md, \"The live view\")"),
        Param("topics", STRS, list(LIVE_TOPICS), "topics to serve (names of the topic contract)",
              parser=_parse_topics, accepts_text="a non-empty subset of: " + ", ".join(tp.TYPES),
              default_text=", ".join(LIVE_TOPICS)),
        Param("message_backlog", INT, 1024, "messages queued per client; a client that reads slower loses the "
              "oldest of its queue (counted: dropped)", low=16, high=1000000),
        Param("control_rate_hz", FLOAT, 0.0, "the loop's sample rate: samples missing between consecutive stamps "
              "of a per-sample topic are counted (gaps_total); 0 = not counted", unit="Hz", nonnegative=True,
              high=1e6),
        Param("forward_hz", FLOAT, 0.0, "samples forwarded per second of run time on each per-sample topic: the "
              "first sample of each 1/forward_hz interval of its stamps (on the sample grid of control_rate_hz, so "
              "the same samples on every topic, and an interval whose first sample was missed forwards none; "
              "without control_rate_hz the first received), the bag keeps them all (heli run --realtime --live: "
              "100 unless given); 0 = every sample", unit="Hz",
              nonnegative=True, high=1e6),
        Param("scheduling", CHOICE, "nice", "the CPU class of the live view's threads: nice (nice 10: the loop's "
              "processes get the CPU first) or idle (SCHED_IDLE: the CPU only when no other process wants it; a "
              "saturated machine then forwards little, counted in gaps_total) (heli run --realtime --live: idle "
              "unless given)", choices=("nice", "idle")),
        Param("parameters", BOOL, False, "serve the parameters of parameter_nodes to the Foxglove parameter panel: "
              "read and set through each node's parameter services, so every change passes the node's own "
              "validation and is a runtime parameter change of the run; off by default: a web page the user opens "
              "could reach a loopback port too (docs/security.md, \"The live view\"; heli run --live-params)"),
        Param("parameter_nodes", STRS, list(PARAMETER_NODES), "the nodes (in the live view's namespace) whose "
              "parameters it serves, as /NODE.PARAMETER; heli run passes the run's own",
              parser=_parse_parameter_nodes, accepts_text="a subset of: " + ", ".join(PARAMETER_NODES),
              default_text=", ".join(PARAMETER_NODES)),
        FROZEN,
    ), description="the live view (`live_view` node and `heli run --live`): the graph's topics over the Foxglove "
                   "WebSocket protocol"),
    NodeSchema("replay", None, node=(
        Param("bag", STR, "", "bag to replay: a rosbag2 bag directory or its .mcap file", required=True,
              accepts_text="an existing, closed bag"),
        Param("rate", FLOAT, 1.0, "replay speed factor: 2.0 replays twice as fast as recorded", positive=True),
        Param("start_offset_s", FLOAT, 0.0, "start this much bag time after the bag's start", unit="s",
              nonnegative=True, note="at most the bag's duration"),
        Param("topics", STRS, [], "bag topics to replay (empty: all of them)",
              accepts_text="a list of the bag's topic names"),
        Param("loop", BOOL, False, "at the end of the bag start again from start_offset_s (until Ctrl-C)"),
        Param("clock", BOOL, False, "publish /clock (rosgraph_msgs/Clock) with the bag time; the bag's own /clock "
              "is then not replayed"),
        Param("clock_rate_hz", FLOAT, 0.0, "/clock ticks per second of wall time; 0: one tick at each log time, "
              "just before the messages logged at that time", unit="Hz", nonnegative=True, note="> 0 only with clock"),
        Param("wait_for_subscribers_s", FLOAT, 0.0, "wait up to this long for a subscriber on every published topic "
              "before starting, and for their acknowledgements at the end; 0: do not wait (as ros2 bag play)",
              unit="s (wall)", nonnegative=True),
        Param("max_chunk_mb", INT, MAX_CHUNK_MB, "refuse a bag chunk (or record) that declares more than this, "
              "before reading it (heli replay --max-chunk-mb)", unit="MiB", low=MAX_CHUNK_MB_RANGE[0],
              high=MAX_CHUNK_MB_RANGE[1]),
    ), description="the bag player (`replay` node and `heli replay`; not a section of the config files)"),
)}


def schema(node: str) -> NodeSchema:
    return SCHEMAS[node]


def node_keys(node: str) -> tuple[str, ...]:
    """Keys of ``node``'s section that only the node reads (``heli sim`` ignores them)."""
    s = SCHEMAS.get(node)
    return s.node_keys() if s is not None else ROS_BUILTIN_PARAMS


# --------------------------------------------------------------------------------------
# Parameter files: which sections apply to a node (the forms rcl accepts)
# --------------------------------------------------------------------------------------
PARAMS_KEY = "ros__parameters"


def file_sections(data: Any, where: str) -> list[tuple[str, dict]]:
    """The ``(node name pattern, parameters)`` of a parameter file's content, in file order.

    A section is ``<name>: ros__parameters: {...}``; a name may be a node's name
    (``plant_sim``), its fully qualified name (``/rig1/plant_sim``) or a pattern with
    wildcards (``/**/plant_sim``, ``/**``, ``/rig1/*``), and namespaces may also nest
    (``rig1: plant_sim: ros__parameters:``), as rcl reads them.  Patterns are returned with
    a leading ``/``.  ``where`` names the file in errors (:class:`ConfigError`)."""
    if data is None:
        return []
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of node names to sections")
    out: list[tuple[str, dict]] = []

    def walk(prefix: str, mapping: dict) -> None:
        for key, value in mapping.items():
            name = f"{prefix}/{str(key).strip('/')}"
            if not isinstance(value, dict) or not value:
                raise ConfigError(f"{name.lstrip('/')}: expected a single '{PARAMS_KEY}' mapping")
            if PARAMS_KEY in value:
                if set(value) != {PARAMS_KEY} or not isinstance(value[PARAMS_KEY], dict):
                    raise ConfigError(f"{name.lstrip('/')}: expected a single '{PARAMS_KEY}' mapping")
                out.append((name, value[PARAMS_KEY]))
            else:
                walk(name, value)

    walk("", data)
    return out


def name_matches(pattern: str, fqn: str) -> bool:
    """True if a parameter file's node name ``pattern`` applies to the node ``fqn``
    (``/ns/name``): a relative name is taken from the root (``plant_sim`` is ``/plant_sim``),
    ``*`` stands for one token and ``**`` for any number of tokens (none included)."""
    pat = [t for t in pattern.split("/") if t]
    name = [t for t in fqn.split("/") if t]

    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(name)
        if pat[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(name) + 1))
        return j < len(name) and (pat[i] == "*" or pat[i] == name[j]) and match(i + 1, j + 1)

    return match(0, 0)


def forms_for(fqn: str) -> list[str]:
    """The section names that apply to node ``fqn`` without other wildcards, for messages."""
    name = fqn.rsplit("/", 1)[-1]
    forms = [fqn, f"/**/{name}", "/**"]
    if fqn.count("/") == 1:
        forms.insert(0, name)
    return forms


def merge_section(into: dict, section: dict) -> dict:
    """``section``'s parameters over ``into``'s, nested groups key by key (a later section of
    a file, or a later file, overrides an earlier one, as rcl merges them)."""
    for k, v in section.items():
        if isinstance(v, dict) and isinstance(into.get(k), dict):
            merge_section(into[k], v)
        else:
            into[k] = v
    return into


def ros_args_params_files(argv: list[str]) -> list[str]:
    """The ``--params-file`` paths in the ``--ros-args`` sections of a command line."""
    files, in_ros = [], False
    it = iter(argv)
    for token in it:
        if token == "--ros-args":
            in_ros = True
        elif token == "--":
            in_ros = False
        elif in_ros and token == "--params-file":
            path = next(it, None)
            if path is not None:
                files.append(path)
        elif in_ros and token.startswith("--params-file="):
            files.append(token.split("=", 1)[1])
    return files


def check_params_files(files: list[str], fqn: str) -> None:
    """:class:`ConfigError` unless some section of the given parameter files applies to node
    ``fqn``: a node that was given files and finds nothing for itself would otherwise run on
    its defaults without a word (rcl ignores a section for another name)."""
    if not files:
        return
    from heli_common import yamlio

    for f in files:
        try:
            sections = file_sections(yamlio.load(Path(f).read_text()), f)
        except Exception:  # noqa: BLE001 - unreadable or not a parameter file
            return  # rcl reads the files first and refuses a bad one with its own message
        if any(name_matches(pattern, fqn) for pattern, _ in sections):
            return
    raise ConfigError(f"{fqn}: no section of --params-file {', '.join(files)} applies to this node; looked for "
                      f"{', '.join(forms_for(fqn))} (or a wildcard pattern matching {fqn})")


# --------------------------------------------------------------------------------------
# docs/parameters.md
# --------------------------------------------------------------------------------------
DOC_PATH = Path(__file__).resolve().parents[2] / "docs" / "parameters.md"

_HEAD = """# Parameters

Generated by `python -m heli_2dof.contract.params --write` from the parameter schemas
(`heli_common/schema.py`; each section's schema sits next to the code that reads it, see
`heli_2dof/contract/params.py`). Do not edit by hand: the test suite checks this file against the
schemas, and that every key of `config/paper.yaml` and `config/realtime.yaml` is in it.

A config file has one `<node>: ros__parameters:` section per node; `heli sim` and the node
graph read the same file. The shipped files name their sections `/**/<node>`, which applies
under any namespace; `<node>`, `/<ns>/<node>` and `/**` are read as rcl reads them
(docs/design.md section 5, "Parameter files"). `--set NODE.PARAM=VALUE` overrides one key
(VALUE is YAML).

- **tunable**: may be changed while the node runs (`ros2 param set`); every other parameter is
  read-only once the node has started.
- Every value is checked by the schema, at start-up and on every runtime change, with one
  message format: `section.key: expected <accepted>, got <value>`. A bad value at start-up is
  one line on stderr and exit status 2; a refused runtime change returns that line as the
  reason and changes nothing.
- ROS types are static: integers are accepted where a double is declared and converted, and
  `ros2 param describe` always shows the declared type.
- Where a scalar has a range, its `ParameterDescriptor` carries it
  (`floating_point_range` / `integer_range`); `additional_constraints` holds the
  "accepted" column.
- Switching a type with `--set` (`--set reference.type=step`,
  `--set fault_injector.faults.<name>.type=bias_step`) drops the keys that came from the file
  and do not belong to the new type; keys given with `--set` are always kept (and checked).
- `use_sim_time` (rclpy's own) is accepted in every section and ignored by `heli sim`.
"""


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _table(params, prefix: str = "", *, where: bool = False) -> list[str]:
    cols = ["parameter", "type", "shape", "default", "accepted", "unit", "tunable"] + (["where"] if where else []) + \
        ["description"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] * len(cols)) + "|"]
    for p, origin in params:
        cells = [f"`{prefix}{p.name}`", p.type_name(), p.shape(), f"`{p.default_doc()}`",
                 _cell(p.accepts()), p.unit or "-", "yes" if p.tunable else "no"]
        if where:
            cells.append(origin)
        cells.append(_cell(p.description))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _variant_lines(v: Variants, prefix: str) -> list[str]:
    lines = ["", f"`{prefix}type`: one of {', '.join(f'`{k}`' for k in v.variants)}"
                 f"{'' if v.selector.required else f' (default `{v.selector.default_doc()}`)'}; "
                 f"{_cell(v.selector.description)}.", ""]
    if v.common:
        lines += ["Keys of every type:", ""] + _table([(p, "") for p in v.common], prefix) + [""]
    for kind, params in v.variants.items():
        if params:
            lines += [f"Type `{kind}`:", ""] + _table([(p, "") for p in params], prefix) + [""]
        else:
            lines += [f"Type `{kind}`: no keys of its own.", ""]
    return lines


def markdown() -> str:
    """The text of ``docs/parameters.md``."""
    out = [_HEAD]
    for s in SCHEMAS.values():
        out += [f"## `{s.name}`", "", f"{s.description[0].upper()}{s.description[1:]}."]
        if isinstance(s.core, Variants):
            out += _variant_lines(s.core, f"{s.groups}.<name>." if s.groups else "")
        rows = []
        if isinstance(s.core, Section):
            rows += [(p, "core") for p in s.core.params]
        rows += [(p, "heli sim + node") for p in s.run] + [(p, "node only") for p in s.node]
        if rows:
            if isinstance(s.core, Variants):
                out += ["Node keys:", ""]
            else:
                out += [""]
            out += _table(rows, where=True) + [""]
        else:
            out += [""]
    return "\n".join(out).rstrip() + "\n"


def documented_keys(node: str) -> set[str]:
    """Every key of ``node``'s section in docs/parameters.md (nested keys as ``faults.*.key``)."""
    s = SCHEMAS[node]
    keys = {p.name for p in s.flat()} | set(ROS_BUILTIN_PARAMS)
    if s.groups and isinstance(s.core, Variants):
        keys |= {f"{s.groups}.*.{p.name}" for p in s.core.union()}
    return keys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m heli_2dof.contract.params", description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--write", action="store_true", help=f"write {DOC_PATH.name}")
    g.add_argument("--check", action="store_true", help=f"exit 1 if {DOC_PATH.name} differs from the schemas")
    args = ap.parse_args(argv)
    text = markdown()
    if args.write:
        DOC_PATH.write_text(text, encoding="utf-8")
        return 0
    if args.check:
        current = DOC_PATH.read_text(encoding="utf-8") if DOC_PATH.is_file() else ""
        if current != text:
            print(f"{DOC_PATH}: out of date; run python -m heli_2dof.contract.params --write", file=sys.stderr)
            return 1
        return 0
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
