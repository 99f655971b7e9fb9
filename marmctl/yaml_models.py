"""YAML files validated by pydantic models, with errors that name the file, the line and the key.

:class:`Document` reads a file with PyYAML's composer (every node keeps its line;
duplicate keys in one mapping are refused), turns it into plain data and notes the line
of every value and every key by its path (``("nodes", 2, "id")``). :meth:`Document.validate`
validates data with a :class:`FileModel` and turns pydantic's errors into
:class:`~marmctl.errors.ConfigError` lines ``file:line: key: what was expected``: the
error's ``loc`` is the same path, so it maps back to a line.

This module imports pydantic (~55 ms): the loaders import it when they read a file, so
that ``marmctl --help`` and the modules of the configuration types do not pay for it.
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import annotated_types as at
import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, WrapValidator

from marmctl.errors import ConfigError

__all__ = ["UNSET", "Document", "FileModel", "NonEmpty", "Scalar", "check",
           "finite_positive", "kind", "period_band", "where"]

#: the default of an optional key whose absence the loader tells apart (``model_dump(
#: exclude_unset=True)`` leaves it out; a ``null`` in the file is still a type error)
UNSET: Any = None

Loc = tuple[Any, ...]
M = TypeVar("M", bound=BaseModel)


class FileModel(BaseModel):
    """A mapping of a configuration file: strict types (no ``"3"`` for 3, no ``1`` for
    true), unknown keys refused, no NaN or infinity, frozen."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True, allow_inf_nan=False,
                              validate_default=False)


NonEmpty = Annotated[str, at.MinLen(1)]


def check(function: Callable[[Any, Any], Any], after: bool = False) -> WrapValidator:
    """A field check ``function(value, context)`` that returns the value or raises
    ValueError with the message (``context``: what the loader passed, e.g. the robot).
    It runs on the input value as it is (after the YAML), before pydantic's own
    (``after``: on the value pydantic validated)."""

    def validate(value: Any, handler: Any, info: ValidationInfo) -> Any:
        if after:
            return function(handler(value), info.context)
        return handler(function(value, info.context))

    return WrapValidator(validate)



def _scalar_text(value: Any, context: Any) -> Any:
    if isinstance(value, int | float | bool) and not isinstance(value, str):
        return str(value)
    return value


#: any single value, as text (``channel: 0`` is ``"0"``)
Scalar = Annotated[str, check(_scalar_text)]


def kind(value: object) -> str:
    """``a mapping``, ``a list`` or the value's repr (for "expected X, got ...")."""
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    return repr(value)


class Document:
    """One YAML file as plain data, with the line of every value and key by its path.

    :raises ConfigError: the file cannot be read, is not valid YAML, is empty, or a
        mapping repeats a key.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        #: relative paths in the file are relative to its directory
        self.base = path.resolve().parent
        self.lines: dict[Loc, int] = {}
        self.key_lines: dict[Loc, int] = {}
        self._constructor = yaml.SafeLoader("")
        self.data = self._convert(self._compose(), ())

    # -- reading
    def _compose(self) -> yaml.Node:
        try:
            text = self.path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot read: {exc.strerror or exc}") from exc
        try:
            root = yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = f":{mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"{self.path}{line}: invalid YAML: {exc.problem}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"{self.path}: invalid YAML: {exc}") from exc
        if root is None:
            raise ConfigError(f"{self.path}: the file is empty")
        return root

    def _convert(self, node: yaml.Node, loc: Loc) -> Any:
        self.lines[loc] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            out: dict[Any, Any] = {}
            for key_node, value_node in node.value:
                if not isinstance(key_node, yaml.ScalarNode):
                    raise self.error(loc, f"expected a single value as key, got "
                                     f"{kind(self._convert(key_node, loc))}")
                key = self._constructor.construct_object(key_node)
                if key in out:
                    raise ConfigError(
                        f"{self.path}:{key_node.start_mark.line + 1}: {where((*loc, key))}: "
                        f"duplicate key (first at line {self.key_lines[(*loc, key)]})")
                self.key_lines[(*loc, key)] = key_node.start_mark.line + 1
                out[key] = self._convert(value_node, (*loc, key))
            return out
        if isinstance(node, yaml.SequenceNode):
            return [self._convert(item, (*loc, i)) for i, item in enumerate(node.value)]
        return self._constructor.construct_object(node)

    # -- errors
    def line(self, loc: Loc, at_key: bool = False) -> int:
        """The line of the value at ``loc`` (of its key with ``at_key``), or of the
        nearest enclosing value the file has."""
        if at_key and loc in self.key_lines:
            return self.key_lines[loc]
        while loc not in self.lines:
            loc = loc[:-1]
        return self.lines[loc]

    def error(self, loc: Loc, text: str, at_key: bool = False,
              key: str | None = None) -> ConfigError:
        """``file:line: key: text`` for the value at ``loc`` (``key``: the key as the
        message names it, default from ``loc``)."""
        name = where(loc) if key is None else key
        prefix = f"{name}: " if name else ""
        return ConfigError(f"{self.path}:{self.line(loc, at_key)}: {prefix}{text}")

    def _written(self, loc: Loc, rel: Loc) -> int:
        """How much of ``rel`` (under ``loc``) the file spells: a shorthand (``wait: 1``
        validated as ``{seconds: 1}``) is named as written."""
        data = self.data
        for c in loc:
            data = data[c] if isinstance(data, dict | list) else None
        for n, c in enumerate(rel):
            if not isinstance(data, dict | list):
                return n
            try:
                data = data[c]
            except (KeyError, IndexError, TypeError):
                return len(rel)
        return len(rel)

    # -- validation
    def validate(self, model: type[M], data: Any = None, loc: Loc = (),
                 context: Any = None) -> M:
        """``model`` validated from the data at ``loc`` (default: the whole file).

        :raises ConfigError: every problem found, one per line, in file order.
        """
        data = self.data if data is None else data
        try:
            return model.model_validate(data, context=context)
        except ValidationError as exc:
            problems = self.problems(model, exc, loc)
            raise ConfigError("\n".join(str(e) for _, e in problems)) from None

    def problems(self, model: type[BaseModel], exc: ValidationError,
                 loc: Loc = ()) -> list[tuple[int, ConfigError]]:
        """pydantic's errors as ``(line, ConfigError)``, in file order, then the missing
        keys (those of one mapping are one error, at the mapping's first line: an unknown
        key is often the missing one misspelt, and comes first)."""
        out: list[tuple[int, ConfigError]] = []
        missing: dict[Loc, list[str]] = {}
        for err in exc.errors():
            rel = tuple(err["loc"])
            if err["type"] == "missing":
                missing.setdefault(rel[:-1], []).append(str(rel[-1]))
                continue
            at_key = err["type"] == "extra_forbidden" or (bool(rel) and rel[-1] == "[key]")
            rel = tuple(c for c in rel if c != "[key]")
            rel = rel[:self._written(loc, rel)]
            text = _message(model, rel, err)
            full = (*loc, *rel)
            error = self.error(full, text, at_key=at_key, key=_where(model, loc, rel))
            out.append((self.line(full, at_key), error))
        out.sort(key=lambda p: p[0])
        for parent, names in missing.items():
            text = f"missing key {names[0]!r}" + (
                f" (also missing: {', '.join(names[1:])})" if names[1:] else "")
            full = (*loc, *parent)
            error = self.error(full, text, key=_where(model, loc, (*parent, names[0])))
            out.append((self.line(full), error))
        return out


def where(loc: Iterable[Any]) -> str:
    """``nodes[2].id``: names as ``.name``, list indices and non-text keys as ``[i]``."""
    text = ""
    for c in loc:
        if isinstance(c, str):
            text += f".{c}" if text else c
        else:
            text += f"[{c!r}]"
    return text


def _where(model: type[BaseModel], prefix: Loc, rel: Loc) -> str:
    """:func:`where`, with the keys of a mapping-typed field as ``[key]`` (text too)."""
    text = where(prefix)
    tp: Any = model
    for c in rel:
        is_key = _origin(tp) is dict
        if is_key or not isinstance(c, str):
            text += f"[{c!r}]"
        else:
            text += f".{c}" if text else c
        tp = _step(tp, c)
    return text


def _unwrap(tp: Any) -> Any:
    """The type under ``Annotated`` and ``X | None``."""
    while True:
        if typing.get_origin(tp) is Annotated:
            tp = typing.get_args(tp)[0]
        elif typing.get_origin(tp) in (typing.Union, types.UnionType):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) != 1:
                return tp
            tp = args[0]
        else:
            return tp


def _origin(tp: Any) -> Any:
    return typing.get_origin(_unwrap(tp))


def _step(tp: Any, c: Any) -> Any:
    """The type one step down ``loc`` from ``tp`` (None: unknown)."""
    tp = _unwrap(tp)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        for name, info in tp.model_fields.items():
            if c in (name, info.alias):
                return _annotated(info)
        return None
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is dict and len(args) == 2:
        return args[1]
    if origin in (list, tuple) and args:
        return args[0]
    return None


def _annotated(info: Any) -> Any:
    tp = info.annotation
    return Annotated[tp, *info.metadata] if info.metadata else tp


def _type_at(model: type[BaseModel], rel: Loc, key: bool) -> Any:
    tp: Any = model
    for c in rel[:-1] if key else rel:
        tp = _step(tp, c)
    if key:
        args = typing.get_args(_unwrap(tp))
        return args[0] if args else None
    return tp


def _bounds(tp: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    while typing.get_origin(tp) is Annotated:
        tp, *meta = typing.get_args(tp)
        for m in meta:
            for part in (m if isinstance(m, at.Interval) else (m,)):
                for name in ("gt", "ge", "lt", "le"):
                    if isinstance(part, getattr(at, name.capitalize())):
                        out[name] = getattr(part, name)
    base = _unwrap(tp)
    if base is float:
        out = {k: float(v) for k, v in out.items()}
    return out


def _lengths(tp: Any) -> tuple[int | None, int | None]:
    """The (min, max) length an ``Annotated`` type allows."""
    low = high = None
    while typing.get_origin(tp) is Annotated:
        tp, *meta = typing.get_args(tp)
        for m in meta:
            low = getattr(m, "min_length", low)
            high = getattr(m, "max_length", high)
    return low, high


def _message(model: type[BaseModel], rel: Loc, err: Any) -> str:
    """What was expected, in the words of the project's messages."""
    kind_ = err["type"]
    value = err.get("input")
    ctx = err.get("ctx") or {}
    if kind_ == "extra_forbidden":
        parent = _unwrap(_type_at(model, rel[:-1], False))
        if isinstance(parent, type) and issubclass(parent, BaseModel):
            names = [i.alias or n for n, i in parent.model_fields.items()]
            if names:
                return f"unknown key (expected one of: {', '.join(names)})"
            return "unknown key (expected no parameters)"
        return "unknown key"
    if kind_ == "value_error":
        return str(ctx.get("error", err["msg"]))
    if kind_ in ("dict_type", "model_type", "model_attributes_type"):
        return f"expected a mapping, got {kind(value)}"
    if kind_ in ("list_type", "tuple_type"):
        return f"expected a list, got {kind(value)}"
    expected = {"int_type": "an integer", "int_from_float": "an integer",
                "int_parsing": "an integer", "float_type": "a number",
                "float_parsing": "a number", "bool_type": "true or false",
                "bool_parsing": "true or false", "string_type": "a non-empty string",
                "string_too_short": "a non-empty string"}.get(kind_)
    if expected is not None and isinstance(value, dict | list):
        return f"expected a single value, got {kind(value)}"
    if expected is not None:
        return f"expected {expected}, got {value!r}"
    if kind_ == "finite_number":
        return f"{value!r} must be a finite number"
    if kind_ in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        b = _bounds(_type_at(model, rel, key=bool(err["loc"]) and err["loc"][-1] == "[key]"))
        if "gt" in b and kind_ == "greater_than":
            return f"{value!r} must be > {b['gt']:g}"
        low = b.get("ge", b.get("gt", "-inf"))
        high = b.get("le", b.get("lt", "inf"))
        return f"{value!r} is outside {low}..{high}"
    if kind_ in ("too_short", "too_long"):
        n, m = _lengths(_type_at(model, rel, False))
        got = ctx.get("actual_length")
        if kind_ == "too_short" and n == 1:
            return "the list is empty"
        what = rel[-1] if rel and isinstance(rel[-1], str) else "values"
        if n == m or (kind_ == "too_long" and m is not None and n is None):
            return f"expected {m if kind_ == 'too_long' else n} {what}, got {got}"
        return f"expected {'at least' if kind_ == 'too_short' else 'at most'} " \
               f"{n if kind_ == 'too_short' else m} {what}, got {got}"
    if kind_ in ("literal_error", "enum"):
        tp = _unwrap(_type_at(model, rel, False))
        options = [str(a) for a in typing.get_args(tp)] if typing.get_origin(tp) is Literal \
            else [str(ctx.get("expected", ""))]
        return f"{value!r} is not one of: {', '.join(options)}"
    text = str(err["msg"])
    return text[:1].lower() + text[1:]


def period_band(low_ms: float, high_ms: float) -> WrapValidator:
    """A client period in ms within ``low_ms..high_ms`` (the server's safety band)."""

    def test(value: Any, context: Any) -> Any:
        # a little tolerance so that 4.44 (the rounded 1/225 s) stays inside
        if isinstance(value, int | float) and not isinstance(value, bool) and not (
                low_ms - 1e-9 <= value <= high_ms + 1e-9):
            raise ValueError(f"{float(value)!r} ms is outside {low_ms:.2f}..{high_ms:.2f} ms "
                             f"({1000 / high_ms:.0f}..{1000 / low_ms:.0f} Hz)")
        return value

    return check(test)


def finite_positive(unit: str = "", allow_zero: bool = False) -> WrapValidator:
    """A number > 0 (``>= 0`` with ``allow_zero``), finite; the message names ``unit``."""
    need = ">= 0" if allow_zero else "> 0"
    suffix = f" {unit}" if unit else ""

    def test(value: Any, context: Any) -> Any:
        if isinstance(value, int | float) and not isinstance(value, bool) and (
                not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero)):
            raise ValueError(f"{float(value)!r}{suffix} must be a finite number {need}")
        return value

    return check(test)
