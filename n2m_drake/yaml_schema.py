"""A pre-check of raw YAML against a dataclass schema, so that a loading error names its field.

Drake's ``yaml_load_typed`` reports a bad value (e.g. ``invalid literal for int()``) without
saying where. `precheck_yaml` walks the document beside the schema's dataclass fields first:
unknown keys, unknown ``!Tag`` names of a union, wrong scalar types and non-mappings are
refused with a dotted path (``robot.base.kp``, ``directives[2]``); Drake-bound structs are
left to Drake's loader.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass

import yaml


class _TagTolerantLoader(yaml.SafeLoader):
    """A SafeLoader that keeps ``!Tag`` nodes as dicts tagged with their name."""


def _construct_tagged(loader, tag_suffix, node):
    if isinstance(node, yaml.MappingNode):
        value = loader.construct_mapping(node, deep=True)
    elif isinstance(node, yaml.SequenceNode):
        value = loader.construct_sequence(node, deep=True)
    else:
        value = loader.construct_scalar(node)
    return _Tagged(tag_suffix, value)


_TagTolerantLoader.add_multi_constructor("!", _construct_tagged)


@dataclass
class _Tagged:
    tag: str
    value: typing.Any


_SCALARS = {float: (int, float), int: (int,), str: (str,), bool: (bool,)}


def precheck_yaml(text: str, schema: type, source: str, error: type[Exception]) -> None:
    """Checks the raw YAML `text` against the dataclass `schema` so errors name the field.

    Drake's loader reports, e.g., ``invalid literal for int()`` without saying
    where; this pass walks our dataclass fields (Drake-bound structs are left
    to Drake) and raises `error` with a dotted path, prefixed by `source`.
    """
    try:
        tree = yaml.load(text, Loader=_TagTolerantLoader)
    except yaml.YAMLError as e:
        raise error(f"{source}: not valid YAML{_yaml_problem(e)}") from e
    if tree is None:
        return
    if not isinstance(tree, dict):
        raise error(f"{source}: the top level must be a mapping of Scenario fields")
    _check_node(tree, schema, "", source, error)


def _yaml_problem(error: yaml.YAMLError) -> str:
    """' at line L, column C: <problem>' of a PyYAML error (its text spans several lines)."""
    mark = getattr(error, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = getattr(error, "problem", None) or str(error).splitlines()[0]
    context = getattr(error, "context", None)
    return f"{where}: {problem}" + (f" ({context})" if context else "")


def _check_node(node, hint, path: str, source: str, error: type[Exception]) -> None:
    origin = typing.get_origin(hint)
    where = path or "<root>"
    if dataclasses.is_dataclass(hint):
        if not isinstance(node, dict):
            raise error(
                f"{source}: field '{where}' must be a mapping of {hint.__name__} fields, "
                f"got {node!r}"
            )
        hints = typing.get_type_hints(hint)
        for key, value in node.items():
            if key not in hints:
                known = ", ".join(sorted(hints))
                raise error(
                    f"{source}: unknown field '{_join(path, key)}' in {hint.__name__} "
                    f"(known fields: {known})"
                )
            _check_node(value, hints[key], _join(path, key), source, error)
    elif origin is list:
        if not isinstance(node, list):
            raise error(f"{source}: field '{where}' must be a list, got {node!r}")
        (item_hint,) = typing.get_args(hint)
        for i, item in enumerate(node):
            _check_node(item, item_hint, f"{where}[{i}]", source, error)
    elif origin is typing.Union and isinstance(node, _Tagged):
        members = {m.__name__: m for m in typing.get_args(hint) if dataclasses.is_dataclass(m)}
        if node.tag not in members:
            raise error(
                f"{source}: field '{where}' has unknown tag !{node.tag}; "
                f"choose one of {', '.join('!' + m for m in members)}"
            )
        _check_node(node.value if node.value != "" else {}, members[node.tag], where, source, error)
    elif hint in _SCALARS:
        if (
            isinstance(node, _Tagged)
            or not isinstance(node, _SCALARS[hint])
            or (hint is not bool and isinstance(node, bool))
        ):
            raise error(f"{source}: field '{where}' must be of type {hint.__name__}, got {node!r}")
    # Anything else (Drake-bound structs, unions) is validated by Drake's loader.


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else str(key)
