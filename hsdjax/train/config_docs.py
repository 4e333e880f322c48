"""What `--help` says about each configuration field: its docstring (the string literal under the
field in the dataclass) and its value in every named preset, per robot where they differ."""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
from collections.abc import Callable

ROBOTS = ("walker", "humanoid")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """{field: docstring} of a dataclass, whitespace collapsed; fields without one are absent.
    A field redeclared without a docstring (a subclass's own default) keeps its base's."""
    docs = {}
    for klass in reversed(cls.__mro__):
        if klass is object or not dataclasses.is_dataclass(klass):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0]
        for node, after in zip(tree.body, tree.body[1:], strict=False):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _show(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def preset_values(name: str, presets: dict[str, Callable[[str], object]]) -> str:
    """'paper, smoke 0.0001; fast 0.001' for field `name` over `presets` ({preset: robot ->
    config}), with 'walker X / humanoid Y' where the robots' values differ."""
    groups: dict[str, list[str]] = {}
    for preset, make in presets.items():
        values = [_show(getattr(make(robot), name)) for robot in ROBOTS]
        shown = values[0] if len(set(values)) == 1 else " / ".join(
            f"{robot} {v}" for robot, v in zip(ROBOTS, values, strict=True))  # fmt: skip
        groups.setdefault(shown, []).append(preset)
    return "; ".join(f"{', '.join(names)}: {value}" for value, names in groups.items())


def help_text(name: str, owners: list[tuple[type, dict, str]]) -> str:
    """A field's --help line: the first owner's docstring, then the preset values of each
    (config class, {preset: robot -> config}, label) owning the field, labelled when several
    owners differ."""
    doc = field_docs(owners[0][0]).get(name, name.replace("_", " "))
    values = [(label, preset_values(name, presets)) for _, presets, label in owners]
    if len({v for _, v in values}) == 1:
        shown = f"Presets: {values[0][1]}."
    else:
        shown = " ".join(f"{label} presets: {v}." for label, v in values)
    return f"{doc} {shown}".replace("%", "%%")
