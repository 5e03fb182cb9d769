"""The config reference, generated from the dataclasses of :mod:`aci.config`.

Every field's meaning is the docstring under it in ``aci/config.py`` (read from the source with
``ast``: Python keeps no field docstrings at run time), its type the annotation and its default
the dataclass default, so the reference cannot drift from the code. ``make docs`` puts it into
``docs/config.md`` through the MkDocs hook ``docs/hooks.py``; ``python docs/gen_config_reference.py``
prints it. ``tests/test_docs.py`` fails when a field has no docstring or is missing here.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import re
import sys
import textwrap
import typing
from pathlib import Path

MARKER = "<!-- config-reference -->"
"""Where in ``docs/config.md`` the generated tables go."""


def config_module():
    root = Path(__file__).resolve().parent.parent
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    import aci.config

    return aci.config


def dataclasses_of(module) -> list[type]:
    """The dataclasses defined in ``module``, in source order."""
    found = [obj for obj in vars(module).values()
             if inspect.isclass(obj) and dataclasses.is_dataclass(obj)
             and obj.__module__ == module.__name__]
    return sorted(found, key=lambda c: inspect.getsourcelines(c)[1])


def field_docstrings(cls) -> dict[str, str]:
    """``{field: docstring}`` for the fields of ``cls`` that have a string literal under them."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    out = {}
    for node, following in zip(body, body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            out[node.target.id] = inspect.cleandoc(following.value.value)
    return out


def annotations_source(cls) -> dict[str, str]:
    """``{field: annotation as written}``."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    return {n.target.id: ast.unparse(n.annotation) for n in tree.body[0].body
            if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
        if dataclasses.is_dataclass(value):
            return "(section)"
    else:
        return "required"
    if isinstance(value, float) and math.isinf(value):
        return "`.inf`"
    if isinstance(value, str):
        return f"`{value}`"
    if value is None:
        return "`null`"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if value == ():
        return "(one entry per agent)"
    return f"`{value!r}`"


def _cell(text: str) -> str:
    """A docstring as one table cell: reST literals as Markdown code, no line breaks, and the
    pipes outside code escaped.

    Python-Markdown's tables (MkDocs) split no cell at a pipe inside a code span, and there a
    backslash is literal: ``|x|`` stays as written, or the page would show ``\\|x\\|``.
    """
    text = " ".join(text.split()).replace("``", "`")
    text = "".join(part if part.startswith("`") else part.replace("|", "\\|")
                   for part in re.split(r"(`[^`]*`)", text))
    for role in (":class:", ":func:", ":meth:", ":data:", ":mod:"):
        text = text.replace(role, "")
    return text


def sections(module) -> list[tuple[str, type]]:
    """``(YAML path, dataclass)`` of every section, from ``ExperimentConfig`` down; dataclasses
    no section reaches come last, under their class name."""
    out: list[tuple[str, type]] = []
    hints_of = lambda c: typing.get_type_hints(c)  # noqa: E731

    def walk(path, cls):
        out.append((path, cls))
        for f in dataclasses.fields(cls):
            tp = hints_of(cls)[f.name]
            if inspect.isclass(tp) and dataclasses.is_dataclass(tp):
                walk(f"{path}.{f.name}" if path else f.name, tp)

    walk("", module.ExperimentConfig)
    walk("agents.N", module.AgentConfig)  # and agent_defaults
    seen = {c for _, c in out}
    out += [(c.__name__, c) for c in dataclasses_of(module) if c not in seen]
    return out


def reference_markdown(module=None) -> str:
    """The tables of every section: key, type, default, meaning."""
    module = module or config_module()
    lines = []
    for path, cls in sections(module):
        docs, types = field_docstrings(cls), annotations_source(cls)
        title = path or "top level"
        summary = _cell(inspect.getdoc(cls) or "")
        lines += [f"### `{title}` {{#{(path or 'top-level').replace('.', '-').lower()}}}", "",
                  f"{summary} (`aci.config.{cls.__name__}`)", ""]
        if path == "agents.N":
            lines += ["Under `agents`, keyed by agent number 1..N; the same keys under "
                      "`agent_defaults` apply to every agent that does not set them.", ""]
        lines += ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
        for f in dataclasses.fields(cls):
            key = f"{path}.{f.name}" if path else f.name
            if key == "agents":  # not a field: from_dict merges it into every agent's entry
                lines.append("| `agent_defaults` | `dict` | `{}` | Keys of "
                             "[`agents.N`](#agents-n), applied to every agent that does not set "
                             "them. |")
            lines.append(f"| `{key}` | `{types.get(f.name, '?')}` | {_default(f)} | "
                         f"{_cell(docs.get(f.name, ''))} |")
        lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    print(reference_markdown())
