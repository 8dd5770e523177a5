"""Bounded YAML parsing: every YAML text the project reads goes through :func:`load`.

``yaml.safe_load`` already refuses tags that build arbitrary objects, but it keeps anchors
and aliases (``&a [...]`` ... ``*a``).  An alias is a second reference to the same node, so
a few hundred characters of nested aliases describe a structure with 10^20 leaves (the
"billion laughs"): harmless to build, but anything that walks it (a ``repr`` for an error
message, a deep copy, a list conversion) never ends or runs out of memory.  Nothing in the
project's configs, ``--set`` values or bag metadata needs aliases, so :func:`load` refuses
them: a container reached twice (an alias of a list or mapping, or a recursive one) raises
:class:`YAMLAliasError`, a ``yaml.YAMLError``, so every caller's existing ``except
yaml.YAMLError`` turns it into its one-line message.  Aliases of scalars are harmless (a
scalar is a leaf) and pass.

The text is also bounded in size (:data:`MAX_TEXT_BYTES`, or the caller's ``max_bytes``):
PyYAML resolves every scalar in Python, so a list of 10^6 numbers takes seconds and
hundreds of MB to build before any key could be checked.  A longer text
raises :class:`YAMLSizeError` (also a ``yaml.YAMLError``) without being parsed.

A mapping that gives the same key twice is refused: PyYAML keeps the last value silently,
so a second ``plant_sim:`` section would replace the first one whole, and a repeated
``delta_g:`` would win over the first.  :class:`YAMLDuplicateKeyError` (a ``yaml.YAMLError``)
names the key by its path (``plant_sim.ros__parameters.delta_g``) and the lines of both
occurrences; :func:`load` reports it before any value is built.  So is nesting deeper than
:data:`MAX_DEPTH` (:class:`YAMLDepthError`): whatever walks the document later (a deep
copy, the parameter checks) recurses.  Keys of a merge (``<<:``)
are not duplicates: YAML lets the mapping's own keys override merged ones.

The text is parsed with libyaml's ``CSafeLoader`` when PyYAML has it (faster and leaner
than the pure-Python loader on large inputs), else ``SafeLoader``; both construct the
same objects.
"""

from __future__ import annotations

from typing import Any

import yaml

_BaseLoader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_MERGE_TAG = "tag:yaml.org,2002:merge"


class YAMLDuplicateKeyError(yaml.YAMLError):
    """A mapping of the YAML text has the same key twice.

    ``key`` is the key's path from the document's root (dotted; ``[i]`` for list items),
    ``first_line`` and ``line`` the 1-based lines of its first and second occurrences."""

    def __init__(self, key: str, first_line: int, line: int) -> None:
        super().__init__(key, first_line, line)
        self.key, self.first_line, self.line = key, first_line, line

    def where(self, name: str | None = None) -> str:
        """One line naming the key and both places, as ``NAME:LINE`` when ``name`` (a file) is given."""
        at = (lambda n: f"{name}:{n}") if name else (lambda n: f"line {n}")
        return f"duplicate key {self.key!r} at {at(self.line)} (first at {at(self.first_line)})"

    def __str__(self) -> str:
        return self.where()


#: Deepest nesting of lists and mappings :func:`load` accepts.  The configs nest four levels
#: (node, ros__parameters, faults, a fault); what reads a document (a deep copy, the checks)
#: recurses, so a text of a few thousand brackets would end in a RecursionError.
MAX_DEPTH = 32


class YAMLDepthError(yaml.YAMLError):
    """The YAML text nests lists or mappings deeper than :data:`MAX_DEPTH`; it is not built."""

    def __init__(self, line: int) -> None:
        super().__init__(line)
        self.line = line

    def __str__(self) -> str:
        return f"lists or mappings nested deeper than {MAX_DEPTH} levels (line {self.line})"


class _Loader(_BaseLoader):
    """The safe loader, refusing duplicate mapping keys (:class:`YAMLDuplicateKeyError`)."""

    def construct_document(self, node):
        _check_duplicates(self, node)
        return super().construct_document(node)


def _key_text(key: Any) -> str:
    text = str(key)
    return text if len(text) <= 80 else text[:77] + "..."


def _check_duplicates(loader, root) -> None:
    """Raise :class:`YAMLDuplicateKeyError` for the first mapping node under ``root`` that
    has a key twice, :class:`YAMLDepthError` for nesting deeper than :data:`MAX_DEPTH`.
    Iterative, and each node is visited once (an alias is the same node)."""
    seen: set[int] = set()
    stack = [(root, "", 0)]
    while stack:
        node, path, depth = stack.pop()
        if id(node) in seen:
            continue
        seen.add(id(node))
        if isinstance(node, (yaml.SequenceNode, yaml.MappingNode)):
            depth += 1
            if depth > MAX_DEPTH:
                raise YAMLDepthError(node.start_mark.line + 1)
        if isinstance(node, yaml.SequenceNode):
            stack.extend((item, f"{path}[{i}]", depth) for i, item in reversed(list(enumerate(node.value))))
        elif isinstance(node, yaml.MappingNode):
            first: dict[Any, int] = {}
            children = []
            for key_node, value_node in node.value:
                if key_node.tag == _MERGE_TAG:
                    children.append((value_node, path, depth))
                    continue
                name = f"{path}.?"
                if isinstance(key_node, yaml.ScalarNode):  # a scalar key is hashable
                    key = loader.construct_object(key_node)
                    line = key_node.start_mark.line + 1
                    name = f"{path}.{_key_text(key)}" if path else _key_text(key)
                    if key in first:
                        raise YAMLDuplicateKeyError(name, first[key], line)
                    first[key] = line
                children.append((value_node, name, depth))
            stack.extend(reversed(children))


class YAMLAliasError(yaml.YAMLError):
    """The YAML text uses an alias of a list or mapping (``*name``), which is refused."""

    def __str__(self) -> str:  # one line, whatever the caller prints
        return "YAML anchors and aliases (&name ... *name) of lists or mappings are not accepted"


#: Longest YAML text :func:`load` parses by default.  The packaged configs are about 3 kB
#: and a bag's metadata.yaml a few kB per topic; 1 MiB leaves room for far larger ones.
MAX_TEXT_BYTES = 1 << 20


class YAMLSizeError(yaml.YAMLError):
    """The YAML text is longer than the limit; it is not parsed."""

    def __init__(self, size: int, limit: int) -> None:
        super().__init__(size, limit)
        self.size, self.limit = size, limit

    def __str__(self) -> str:
        return f"{self.size} bytes of YAML, more than the {self.limit} accepted"


def load(text: str | bytes, *, max_bytes: int = MAX_TEXT_BYTES) -> Any:
    """``yaml.safe_load(text)``, refusing aliases of containers and texts longer than
    ``max_bytes`` (see the module docstring)."""
    check_size(len(text), max_bytes)
    doc = yaml.load(text, Loader=_Loader)  # noqa: S506 - a safe loader
    _check_tree(doc)
    return doc


def check_size(size: int, max_bytes: int = MAX_TEXT_BYTES) -> None:
    """Raise :class:`YAMLSizeError` if ``size`` (bytes, or characters) is over ``max_bytes``
    (lets a caller refuse a file by its size before reading it)."""
    if size > max_bytes:
        raise YAMLSizeError(size, max_bytes)


def _check_tree(doc: Any) -> None:
    """Raise :class:`YAMLAliasError` if a list or mapping of ``doc`` is reachable twice.

    Iterative (no recursion limit) and linear in the size of the text: each container is
    entered once, and the walk stops at the first one met a second time."""
    seen: set[int] = set()
    stack = [doc]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            children = list(node.keys()) + list(node.values())
        elif isinstance(node, (list, tuple, set)):
            children = node
        else:
            continue
        if id(node) in seen:
            raise YAMLAliasError()
        seen.add(id(node))
        stack.extend(c for c in children if isinstance(c, (dict, list, tuple, set)))
