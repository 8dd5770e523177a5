"""Config files: one ``<node>: ros__parameters:`` section per node, plus ``--set`` overrides.

The same YAML file is loaded by the in-process runner (``heli sim``) and, as a ROS 2
``--params-file``, by the nodes.  ``--set NODE.PARAM=VALUE`` overrides one parameter of one
node's section; VALUE is parsed as YAML, so ``--set plant_sim.omega=[-1.0,1.0]`` gives a
two-element list.  PARAM may be dotted to reach nested parameters, e.g.
``--set fault_injector.faults.paper_bias.start_s=3.0``.  Setting a type
(``--set reference.type=step``) drops the file's keys of the old type (:func:`apply_overrides`).
The keys of each section and what they accept: :mod:`heli_2dof.contract.params`, docs/parameters.md.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import yaml

from heli_2dof.contract.params import file_sections, forms_for, merge_section, name_matches, node_keys, schema
from heli_common import yamlio
from heli_common.errors import ConfigError
from heli_common.validate import checked_path, short_repr

NODES = ("plant_sim", "fault_injector", "reference", "adaptive_controller", "lqr_controller", "recorder", "rig_driver",
         "live_view")

Config = dict[str, dict[str, Any]]

def core_section(cfg: Config, node: str) -> dict[str, Any]:
    """The part of a node's section that ``heli sim`` reads: the keys that only the node reads
    (:func:`heli_2dof.contract.params.node_keys`) removed."""
    drop = node_keys(node)
    return {k: v for k, v in cfg.get(node, {}).items() if k not in drop}


def load_config(path: str | os.PathLike, namespace: str = "/") -> Config:
    """Read a parameter file.

    Section names take the forms rcl accepts (:func:`heli_2dof.contract.params.file_sections`):
    ``plant_sim``, ``/rig1/plant_sim``, ``/**/plant_sim``, ``/**``; the sections that apply to
    each node in ``namespace`` are merged in file order, as the node itself would merge them.
    The values are not validated (the node schemas do that).

    Parameters
    ----------
    path : str or os.PathLike
        The YAML parameter file.
    namespace : str
        The namespace the nodes run in.

    Returns
    -------
    Config
        ``{node: parameters}`` for every node; an empty dict for a node without sections.

    Raises
    ------
    ConfigError
        The file is missing, unreadable, too large, not valid YAML, repeats a key or uses
        an alias; a section is malformed or names an unknown node; a node has sections in
        the file, none of which applies in ``namespace`` (it would run on its defaults).
    """
    p = checked_path("--config", path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r}: no such file")
    try:
        yamlio.check_size(p.stat().st_size)  # before reading: a huge file is refused at once
        data = yamlio.load(p.read_text())
    except yamlio.YAMLDuplicateKeyError as exc:
        raise ConfigError(f"config file {str(p)!r}: {exc.where(str(p))}") from None
    except (yamlio.YAMLAliasError, yamlio.YAMLSizeError, yamlio.YAMLDepthError) as exc:
        raise ConfigError(f"config file {str(p)!r}: {exc}") from None
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"config file {str(p)!r}: not valid YAML{where}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {str(p)!r}: cannot be read ({exc.__class__.__name__})") from None
    sections = file_sections(data, f"config file {str(p)!r}")
    cfg: Config = {node: {} for node in NODES}
    named: dict[str, list[str]] = {node: [] for node in NODES}  # sections of a node that do not apply
    applied: set[str] = set()
    for pattern, section in sections:
        last = pattern.rsplit("/", 1)[-1]
        if last not in NODES and last not in ("*", "**"):
            shown = pattern[1:] if pattern.count("/") == 1 else pattern
            raise ConfigError(f"config file {str(p)!r}: unknown node {shown!r}; valid nodes are: {', '.join(NODES)}")
        for node in NODES:
            fqn = f"{namespace.rstrip('/')}/{node}"
            if name_matches(pattern, fqn):
                merge_section(cfg[node], copy.deepcopy(section))
                applied.add(node)
            elif last == node:
                named[node].append(pattern)
    for node, patterns in named.items():
        if patterns and node not in applied:
            fqn = f"{namespace.rstrip('/')}/{node}"
            raise ConfigError(f"config file {str(p)!r}: no section applies to {fqn} (the file has "
                              f"{', '.join(patterns)}); looked for {', '.join(forms_for(fqn))}")
    return cfg


def check_params_file(path: str) -> None:
    """Refuse a node's ``--params-file`` that gives a key twice (ConfigError naming the key and
    ``FILE:LINE`` of both): rcl, which parses the file for the node, merges repeated node
    sections and keeps the last of repeated parameters, silently.  Everything else about the
    file (unreadable, not YAML, too long) is left to rcl, which reports it in its own way."""
    try:
        p = Path(path)
        yamlio.check_size(p.stat().st_size)
        yamlio.load(p.read_text())
    except yamlio.YAMLDuplicateKeyError as exc:
        raise ConfigError(f"--params-file {path!r}: {exc.where(path)}") from None
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError):
        return


def parse_override(text: str) -> tuple[str, list[str], Any]:
    """Split ``NODE.PARAM[.SUB...]=YAML`` into (node, [param, sub...], value)."""
    if "=" not in text:
        raise ConfigError(f"--set {short_repr(text)}: expected NODE.PARAM=VALUE")
    lhs, rhs = text.split("=", 1)
    parts = lhs.strip().split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {short_repr(text)}: expected NODE.PARAM=VALUE")
    if parts[0] not in NODES:
        raise ConfigError(f"--set {short_repr(text)}: unknown node {short_repr(parts[0])}; valid nodes are: {', '.join(NODES)}")
    try:
        value = yamlio.load(rhs) if rhs.strip() else None
    except (yamlio.YAMLAliasError, yamlio.YAMLSizeError, yamlio.YAMLDuplicateKeyError, yamlio.YAMLDepthError) as exc:
        raise ConfigError(f"--set {lhs.strip()[:80]}: {exc}") from None
    except yaml.YAMLError:
        raise ConfigError(f"--set {short_repr(text)}: VALUE is not valid YAML") from None
    return parts[0], parts[1:], value


def apply_overrides(cfg: Config, overrides: list[str] | None) -> Config:
    """A copy of ``cfg`` with every ``--set`` override applied, in order.

    Switching a type (``reference.type``, ``fault_injector.faults.<name>.type``) drops the
    keys of that group that came from ``cfg`` and do not belong to the new type, so
    ``--set reference.type=step`` works on a file written for a sine.  Keys given with
    ``--set`` are kept whatever the type, so a key that does not fit is still an error
    (when the config is validated: apply_overrides itself validates no value).

    Parameters
    ----------
    cfg : Config
        ``{node: parameters}`` (:func:`load_config`); not modified.
    overrides : list of str or None
        ``NODE.PARAM[.SUB...]=YAML`` strings.

    Returns
    -------
    Config

    Raises
    ------
    ConfigError
        An override without ``=`` or ``NODE.PARAM``, with an unknown node, or whose value
        is not valid YAML.
    """
    out = copy.deepcopy(cfg)
    given: set[tuple[str, ...]] = set()
    switched: list[tuple[str, tuple[str, ...]]] = []
    for text in overrides or []:
        node, keys, value = parse_override(text)
        d = out.setdefault(node, {})
        for k in keys[:-1]:
            nxt = d.get(k)
            if not isinstance(nxt, dict):
                nxt = d[k] = {}
            d = nxt
        d[keys[-1]] = value
        given.add((node, *keys))
        if keys[-1] == "type":
            switched.append((node, tuple(keys[:-1])))
    for node, path in switched:
        _drop_other_type_keys(out, node, path, given)
    return out


def _drop_other_type_keys(cfg: Config, node: str, path: tuple[str, ...], given: set[tuple[str, ...]]) -> None:
    variants = schema(node).variants_at(path)
    group: Any = cfg.get(node, {})
    for k in path:
        group = group.get(k) if isinstance(group, dict) else None
    if (variants is None or not isinstance(group, dict) or not isinstance(group.get("type"), str)
            or group["type"] not in variants.variants):
        return  # not a typed group, or an invalid type (e.g. a list): the validation reports it
    keep = set(variants.keys_for(group["type"]))
    if not path:
        keep |= set(node_keys(node))
    for k in list(group):
        if k not in keep and (node, *path, k) not in given:
            del group[k]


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
