"""Raw config data: the YAML reader, ``--set`` overrides and the typed build of dataclasses.

:func:`load_raw` reads a YAML file (a key given twice is an error), :func:`apply_overrides` /
:func:`apply_settings` set dotted keys, and :func:`build_dataclass` turns plain data into a
frozen dataclass with every type checked. Nothing here knows the config's sections:
:mod:`aci.config` holds the schema and :func:`aci.config.from_dict`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import typing
from pathlib import Path

import numpy as np
import yaml

from .plugins import PythonObject, as_config_value
from .values import ConfigError, Errors


def to_plain(obj):
    """Plain data of a config; a :class:`~aci.plugins.PythonObject` stays itself (:func:`yaml_data`
    writes it as its marker)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, float) and math.isinf(obj):
        return ".inf" if obj > 0 else "-.inf"
    return obj


def yaml_data(obj) -> tuple:
    """``(data, markers)``: plain data with every :class:`~aci.plugins.PythonObject` replaced by its
    marker (``<not reloadable: ...>``), and those markers."""
    markers = []

    def plain(value):
        if isinstance(value, PythonObject):
            markers.append(value.marker())
            return value.marker()
        if isinstance(value, list):
            return [plain(v) for v in value]
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(obj), markers


def python_objects(data: dict) -> dict:
    """Raw config data with the Python objects that a config may hold where YAML has a name or a
    list made config values: each ``dynamics.kind`` and ``basis.kind`` (network, ``agent_defaults``,
    each agent) by :func:`aci.plugins.as_config_value`; ``graph.adjacency`` a NumPy array as its
    nested list, a ``networkx.DiGraph`` as its matrix (:func:`digraph_adjacency`). The rest is
    untouched (and not copied)."""
    data = dict(data)

    def kinds(node, *sections):
        if not isinstance(node, dict):
            return node
        node = dict(node)
        for section in sections:
            block = node.get(section)
            if isinstance(block, dict) and "kind" in block:
                node[section] = {**block, "kind": as_config_value(block["kind"])}
        return node

    data = kinds(data, "dynamics")
    if "agent_defaults" in data:
        data["agent_defaults"] = kinds(data["agent_defaults"], "dynamics", "basis")
    agents = data.get("agents")
    if isinstance(agents, dict):
        data["agents"] = {k: kinds(a, "dynamics", "basis") for k, a in agents.items()}
    elif isinstance(agents, (list, tuple)):
        data["agents"] = [kinds(a, "dynamics", "basis") for a in agents]
    graph = data.get("graph")
    if isinstance(graph, dict) and "adjacency" in graph:
        adjacency = graph["adjacency"]
        if isinstance(adjacency, np.ndarray):
            data["graph"] = {**graph, "adjacency": adjacency.tolist()}
        elif type(adjacency).__module__.split(".")[0] == "networkx":
            data["graph"] = {**graph, "adjacency": digraph_adjacency(adjacency)}
    return data


def digraph_adjacency(graph) -> list:
    """The adjacency matrix ``a_ij`` (nested list) of a ``networkx.DiGraph``: an edge ``j -> i``
    means that agent ``i`` hears agent ``j``, with ``a_ij`` its ``weight`` attribute (1 without
    one). The agents are the nodes in sorted order where they sort (e.g. 1..N), else in the
    graph's order; the pinning is given beside it, ``graph.pinning``, in the same order."""
    if not graph.is_directed():
        raise ConfigError("graph.adjacency: a networkx graph must be a DiGraph (an edge j -> i: agent "
                          "i hears agent j); an undirected graph has no direction to hear along")
    nodes = list(graph.nodes)
    try:
        nodes = sorted(nodes)
    except TypeError:  # nodes of mixed types keep the graph's order
        pass
    index = {node: k for k, node in enumerate(nodes)}
    rows = [[0.0] * len(nodes) for _ in nodes]
    for j, i, weight in graph.edges(data="weight", default=1.0):
        rows[index[i]][index[j]] = weight
    return rows


def _is_dataclass_type(tp) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _coerce(value, tp, where):
    """Convert a YAML scalar to the declared type, or raise ConfigError."""
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and value.strip().lower() in (".inf", "inf", "infinity"):
            return math.inf
        if isinstance(value, str):
            # PyYAML follows YAML 1.1, which reads 1e-3 (no dot) as a string.
            try:
                value = float(value)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond the float range
            raise ConfigError(f"{where}: {value} is too large for a float") from None
        if math.isnan(value):
            raise ConfigError(f"{where}: NaN is not a valid value")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def build_dataclass(cls, data, where, errors: Errors | None = None, extra_keys: tuple = ()):
    """``cls`` from a mapping, each value coerced to its field's type.

    With ``errors``, the messages go there and the result keeps the defaults of the fields in
    error (so that the rest can still be validated); without, they are raised together.
    ``extra_keys`` are valid keys that the caller reads itself (listed among the valid ones).
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        message = f"{where or 'config'}: expected a mapping, got {data!r}"
        if errors is None:
            raise ConfigError(message)
        errors.messages.append(message)
        return cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    collect = errors is not None
    errors = Errors() if errors is None else errors
    # agent_defaults is read by from_dict before the rest reaches here, but is valid all the same
    valid = [*fields, *extra_keys]
    errors.messages += [f"unknown key {k!r} in {where or 'the config'}; valid keys: "
                        f"{', '.join(valid)}" for k in data if k not in fields]
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for name, value in data.items():
        if name not in fields:
            continue
        tp = hints[name]
        sub = f"{where}.{name}" if where else name
        optional = _optional_dataclass(tp)
        with errors.check():
            if _is_dataclass_type(tp):
                kwargs[name] = build_dataclass(tp, value, sub, errors if collect else None)
            elif optional is not None and value is not None:
                kwargs[name] = build_dataclass(optional, value, sub, errors if collect else None)
            elif isinstance(value, PythonObject):  # a kind given as a Python object
                kwargs[name] = value
            elif tp in (bool, int, float, str):
                kwargs[name] = _coerce(value, tp, sub)
            else:
                kwargs[name] = copy.deepcopy(value)
    if not collect:
        errors.raise_any()
    return cls(**kwargs)


def _optional_dataclass(tp):
    """``D`` for a field typed ``D | None`` with ``D`` a dataclass, else None."""
    args = typing.get_args(tp)
    if len(args) == 2 and type(None) in args:
        inner = next(a for a in args if a is not type(None))
        if _is_dataclass_type(inner):
            return inner
    return None


def merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "Q_neighbours":
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def set_in(raw, parts) -> bool:
    """Whether the dotted path ``parts`` (or a leaf on its way) is set in the raw mapping."""
    node = raw
    for p in parts:
        if not isinstance(node, dict):
            return True  # a leaf value on the way: the path's value comes from here
        key = _key(node, p)
        if key not in node:
            return False
        node = node[key]
    return True


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML) to raw config data.

    Every malformed override is reported, together, as a :class:`ConfigError`.
    """
    errors = Errors()
    settings = []
    for item in overrides:
        with errors.check():
            if "=" not in item:
                raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. solver.step_size=1e-3")
            key, text = item.split("=", 1)
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError as err:
                raise ConfigError(f"--set {item!r}: the value {text!r} is not valid YAML "
                                  f"({_yaml_problem(err)}); quote a string, close brackets: "
                                  f"e.g. [1, 2]") from None
            settings.append((key, value))
    errors.raise_any()
    return apply_settings(data, settings)


def apply_settings(data: dict, settings) -> dict:
    """Set dotted keys to values (``{"solver.duration": 2.0}`` or pairs) in raw config data.

    The Python form of ``--set``: values are Python objects, not YAML text. A new key that is a
    number (``agents.5.Q_neighbours.2``) is the integer, as YAML would read it in a file.
    """
    data = copy.deepcopy(data)
    items = settings.items() if isinstance(settings, dict) else settings
    errors = Errors()
    for key, value in items:
        with errors.check():
            if not isinstance(key, str) or not key.strip():
                raise ConfigError(f"override {key!r}: expected a dotted key such as solver.step_size")
            node = data
            parts = key.strip().split(".")
            for part in parts[:-1]:
                k = _key(node, part)
                if node.get(k) is None:
                    node[k] = {}
                node = node[k]
                if not isinstance(node, dict):
                    raise ConfigError(f"--set {key}: {part!r} is not a section")
            node[_key(node, parts[-1])] = copy.deepcopy(value)
    errors.raise_any()
    return data


def _key(node, part):
    """The key of ``node`` that the dotted-path part ``part`` names: an existing key as written,
    else a whole number as an int (YAML reads the key ``2:`` of a file as the integer 2)."""
    if part in node:
        return part
    if part.isdigit():
        return int(part)
    return part


def _yaml_problem(err: yaml.YAMLError) -> str:
    """PyYAML's error without its ``"<unicode string>"`` source lines: the problem and where."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    context = getattr(err, "context", None)
    text = f"{context}, {problem}" if context else problem
    if mark is not None:
        text += f" at line {mark.line + 1}, column {mark.column + 1}"
    return text


class _UniqueKeyLoader(getattr(yaml, "CSafeLoader", yaml.SafeLoader)):
    """PyYAML's safe loader, except that a key given twice in one mapping is an error.

    PyYAML keeps the last value silently, so a setting edited in one place and left in another
    would quietly lose the edit. It parses with libyaml where PyYAML has it (the same data, 4x
    faster: a thousand-agent config of 11 MB took 66 s in pure Python at load 6).
    """

    def construct_mapping(self, node, deep=False):
        seen = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *anchor`, expanded by PyYAML
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: construct_mapping reports it
                break
            if duplicate:
                raise ConfigError(
                    f"line {key_node.start_mark.line + 1}: the key {key!r} appears twice in one "
                    f"mapping (first on line {seen[key] + 1}); keep one"
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def load_raw(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)  # noqa: S506 - a safe loader
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f":{mark.line + 1}:{mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{path}{at}: not valid YAML: {_yaml_problem(err)}") from None
    return data or {}
