"""Config files: one ``<node>: ros__parameters:`` section per node, plus ``--set`` overrides.

The same YAML file is loaded by the in-process runner (``heli sim``) and, as a ROS 2
``--params-file``, by the nodes.  ``--set NODE.PARAM=VALUE`` overrides one parameter of one
node's section; VALUE is parsed as YAML, so ``--set plant_sim.omega=[-1.0,1.0]`` gives a
two-element list.  PARAM may be dotted to reach nested parameters, e.g.
``--set fault_injector.faults.paper_bias.start_s=3.0``.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import yaml

from heli_common.errors import ConfigError

NODES = ("plant_sim", "fault_injector", "reference", "adaptive_controller", "lqr_controller", "recorder")

Config = dict[str, dict[str, Any]]

_ROS = ("use_sim_time",)
#: The real-time settings of the critical-path nodes (heli_2dof.ros.rt.REALTIME_SPECS).
RT_KEYS = ("rt_priority", "cpu_affinity", "lock_memory", "gc", "rt_strict")
#: plant_sim's arming of the real-time loop (heli_2dof.ros.nodes.plant_sim.ARMING_SPECS).
ARMING_KEYS = ("arm_samples", "arm_timeout_s")
#: Parameters that only the nodes read (timing, safety, lifecycle); ``heli sim`` ignores them.
NODE_KEYS: dict[str, tuple[str, ...]] = {
    "plant_sim": _ROS + ("mode", "real_time_factor", "command_timeout_s", "command_timeout_action",
                         "autostart", "wait_for_subscribers", "publish_clock", "run_label")
                 + ARMING_KEYS + RT_KEYS,
    "reference": _ROS + RT_KEYS,
    "fault_injector": _ROS + RT_KEYS,
    "adaptive_controller": _ROS + ("control_rate_hz", "state_timeout_s") + RT_KEYS,
    "lqr_controller": _ROS + ("control_rate_hz", "state_timeout_s") + RT_KEYS,
    "recorder": _ROS + ("bag", "topics", "flush_period_s", "compression", "overwrite", "control_rate_hz",
                        "stop_grace_s") + RT_KEYS,
}


def core_section(cfg: Config, node: str) -> dict[str, Any]:
    """The part of a node's section that the numerical core reads (node-only keys removed)."""
    return {k: v for k, v in cfg.get(node, {}).items() if k not in NODE_KEYS.get(node, ())}


def load_config(path: str | os.PathLike) -> Config:
    """Read a parameter file and return ``{node: parameters}`` (empty dict for absent nodes)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r}: no such file")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"config file {str(p)!r}: not valid YAML{where}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {str(p)!r}: cannot be read ({exc.__class__.__name__})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r}: expected a mapping of node names to sections")
    cfg: Config = {node: {} for node in NODES}
    for node, section in data.items():
        if node not in NODES:
            raise ConfigError(f"config file {str(p)!r}: unknown node {node!r}; valid nodes are: {', '.join(NODES)}")
        if not isinstance(section, dict) or set(section) != {"ros__parameters"} or not isinstance(section["ros__parameters"], dict):
            raise ConfigError(f"{node}: expected a single 'ros__parameters' mapping")
        cfg[node] = section["ros__parameters"]
    return cfg


def parse_override(text: str) -> tuple[str, list[str], Any]:
    """Split ``NODE.PARAM[.SUB...]=YAML`` into (node, [param, sub...], value)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected NODE.PARAM=VALUE")
    lhs, rhs = text.split("=", 1)
    parts = lhs.strip().split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: expected NODE.PARAM=VALUE")
    if parts[0] not in NODES:
        raise ConfigError(f"--set {text!r}: unknown node {parts[0]!r}; valid nodes are: {', '.join(NODES)}")
    try:
        value = yaml.safe_load(rhs) if rhs.strip() else None
    except yaml.YAMLError:
        raise ConfigError(f"--set {text!r}: VALUE is not valid YAML") from None
    return parts[0], parts[1:], value


def apply_overrides(cfg: Config, overrides: list[str] | None) -> Config:
    """Return a copy of ``cfg`` with every ``--set`` override applied, in order."""
    out = copy.deepcopy(cfg)
    for text in overrides or []:
        node, keys, value = parse_override(text)
        d = out.setdefault(node, {})
        for k in keys[:-1]:
            nxt = d.get(k)
            if not isinstance(nxt, dict):
                nxt = d[k] = {}
            d = nxt
        d[keys[-1]] = value
    return out


def default_config_dir() -> Path:
    """The packaged config/ folder: the source tree's, or share/heli_2dof/config when installed."""
    here = Path(__file__).resolve().parents[2] / "config"
    if here.is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("heli_2dof")) / "config"
    except Exception:  # noqa: BLE001 - no ament index: fall back to the source layout
        return here
