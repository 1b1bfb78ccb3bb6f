"""One way between a config dataclass and its values from outside: the field types
read with ``typing.get_origin``/``get_args`` (:func:`field_type`), one value
converter for YAML, ``--set`` and flags (:func:`parse_value`), one flag per field
(:func:`add_arguments`) and back (:func:`from_namespace`), help from the field
docstrings (:func:`field_docs`).

Every stage's flags come from here (``rfp train``'s ``--set key=value`` goes through
:func:`parse_value` too), so a field's type, default and help are written once, in
its dataclass.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import textwrap
import types
import typing
from dataclasses import MISSING, dataclass, fields
from typing import Any, get_args, get_origin, get_type_hints

#: Words a flag of an optional field accepts for None.
NONE_WORDS = ("none", "null")
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
#: Order in which the members of a union are tried (``int | str``: 3 is an int).
_PRIORITY = (bool, int, float, tuple, str)


@dataclass(frozen=True)
class FieldType:
    """A field's type: its members (``int | str`` -> ``(int, str)``; a tuple type
    as ``tuple``) and whether None is allowed; ``item`` is a tuple's item type."""

    members: tuple[type, ...]
    optional: bool
    item: type | None = None

    @property
    def name(self) -> str:
        names = [
            f"tuple[{self.item.__name__}, ...]" if m is tuple else m.__name__
            for m in self.members
        ]
        return " | ".join(names + (["None"] if self.optional else []))


def field_type(hint: Any) -> FieldType:
    """The :class:`FieldType` of a resolved type hint."""
    union = get_origin(hint) in (typing.Union, types.UnionType)
    args = get_args(hint) if union else (hint,)
    optional = type(None) in args
    members, item = [], None
    for a in args:
        if a is type(None):
            continue
        if get_origin(a) is tuple:
            inner = [x for x in get_args(a) if x is not Ellipsis]
            item = inner[0] if inner else str
            members.append(tuple)
        else:
            members.append(a)
    order = {t: i for i, t in enumerate(_PRIORITY)}
    members.sort(key=lambda t: order.get(t, len(order)))
    return FieldType(tuple(members), optional, item)


def _convert(value: Any, kind: type, item: type | None) -> Any:
    if kind is bool:
        if isinstance(value, bool):
            return value
        text = str(value).lower()
        if text in _TRUE:
            return True
        if text in _FALSE:
            return False
        raise ValueError(f"expected true/false, got {value!r}")
    if kind is int:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"expected an integer, got {value!r}")
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ValueError(f"expected an integer, got {value!r}") from None
    if kind is float:
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ValueError(f"expected a number, got {value!r}") from None
    if kind is tuple:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            value = [value]
        return tuple(_convert(v, item or str, None) for v in value)
    if kind is str:
        return str(value)
    return kind(value)


def parse_value(value: Any, hint: Any, none_words: tuple[str, ...] = ()) -> Any:
    """``value`` (a YAML value or a command-line string) as the type ``hint``
    declares; a ValueError says what was expected. None passes for an optional
    field, and so does a string in ``none_words`` (flags pass :data:`NONE_WORDS`)."""
    ft = field_type(hint)
    if value is None or (isinstance(value, str) and value.lower() in none_words):
        if ft.optional:
            return None
        if value is None:
            raise ValueError(f"null is not allowed (type {ft.name})")
    errors = []
    for kind in ft.members:
        try:
            return _convert(value, kind, ft.item)
        except ValueError as e:
            errors.append(str(e))
    raise ValueError(errors[0] if len(errors) == 1 else "; ".join(errors))


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass, read from its source (and
    its bases' sources, so an inherited field keeps its docstring)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if klass is object:
            continue
        try:
            src = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        body = ast.parse(textwrap.dedent(src)).body[0].body
        for prev, node in zip(body, body[1:], strict=False):
            if (
                isinstance(prev, ast.AnnAssign)
                and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)
            ):
                docs[prev.target.id] = node.value.value.strip()
    return docs


def _default(f) -> Any:
    return f.default_factory() if f.default is MISSING else f.default


def _flag_type(name: str, hint: Any):
    """A string-to-value function for argparse (its errors name the flag)."""

    def parse(text: str):
        try:
            return parse_value(text, hint, NONE_WORDS)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"{text!r}: {e}") from None

    parse.__name__ = field_type(hint).name
    return parse


def add_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    custom: dict[str, dict[str, Any]] | None = None,
    repeat: tuple[str, ...] = (),
    skip: tuple[str, ...] = (),
    show_default: bool = True,
) -> None:
    """One flag per field of the dataclass ``cls``: ``--max-actors`` for
    ``max_actors``, typed by :func:`parse_value`, the field's default, its
    docstring as help. A bool field is ``--x/--no-x``; a tuple field takes
    comma-separated items, or repeats (``--data A --data B``) when in ``repeat``.

    ``custom`` adds or replaces argparse keywords per field (``choices``,
    ``metavar``, ``required``, ``names`` for the option strings, ``group`` for a
    mutually exclusive group, ``help_extra`` appended to the help); ``skip`` leaves
    fields out (the stage adds them itself).
    """
    custom = custom or {}
    docs = field_docs(cls)
    hints = get_type_hints(cls)
    for f in fields(cls):
        if f.name in skip:
            continue
        extra = dict(custom.get(f.name, {}))
        names = extra.pop("names", ["--" + f.name.replace("_", "-")])
        target = extra.pop("group", parser)
        default = _default(f)
        text = " ".join(docs.get(f.name, "").replace("``", "").split())
        text += extra.pop("help_extra", "")
        hint = hints[f.name]
        ft = field_type(hint)
        kw: dict[str, Any] = {"dest": f.name, "default": default}
        if ft.members == (bool,) and not ft.optional:
            kw["action"] = argparse.BooleanOptionalAction
        elif ft.members == (tuple,) and f.name in repeat:
            kw.update(action="append", default=[], type=_flag_type(f.name, ft.item))
        else:
            kw["type"] = _flag_type(f.name, hint)
        if show_default and kw.get("action") != "append" and not extra.get("required"):
            text += f" (default: {default})"
        kw["help"] = text
        kw.update(extra)
        target.add_argument(*names, **kw)


def from_namespace(cls: type, args: argparse.Namespace) -> Any:
    """The dataclass ``cls`` from parsed arguments holding one attribute per field
    (what :func:`add_arguments` makes): repeated flags' lists become tuples, a
    repeatable flag given no times keeps the field's default."""
    hints = get_type_hints(cls)
    values = {}
    for f in fields(cls):
        if not hasattr(args, f.name):
            continue
        v = getattr(args, f.name)
        if isinstance(v, list) and tuple in field_type(hints[f.name]).members:
            v = tuple(v) if v else _default(f)
        values[f.name] = v
    return cls(**values)
