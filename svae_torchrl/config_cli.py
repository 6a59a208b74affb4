"""One command line for every config dataclass: each field a ``--flag``, typed and bounded by its annotation and
documented by its comment, plus ``--config FILE`` (JSON or TOML) whose values the flags given with it override.

    @dataclass(frozen=True)
    class RunConfig:
        steps: PositiveInt = 300  # optimiser steps
        lr: PositiveFloat = 1e-3  # Adam learning rate
        skills: tuple[str, ...] = ()  # comma-separated on the command line: --skills kick,spin

        def __post_init__(self) -> None:
            check_fields(self)  # the same validators for values given in Python or read from a file

    parser = ConfigParser(RunConfig, description="Train a thing.")
    parser.add_argument("--install", action="store_true")  # options that are not fields stay plain argparse
    config, extra = parser.parse_or_exit(sys.argv[1:])     # a bad value: usage error (exit 2) naming it

Every source of a value goes through the one validator of its field (:mod:`svae_torchrl.arg_types`): a flag's
text directly; a file's or a Python value after a type check, as its text. So ``steps = 0`` in a file, ``--steps 0``
and ``RunConfig(steps=0)`` fail with the same message. Booleans are ``true`` / ``false`` (a bare ``--flag`` is
true); tuples are comma-separated on the command line and lists in a file. Paths in a file are read as given
(relative ones from the current directory, as on the command line).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import functools
import inspect
import io
import json
import numbers
import os
import textwrap
import tokenize
import tomllib
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Generic, TypeVar

from svae_torchrl.arg_types import (
    finite_float,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    strict_bool,
)
from svae_torchrl.safe_files import CorruptFileError, atomic_write_text, open_regular

__all__ = ["ConfigError", "ConfigParser", "NonNegativeFloat", "NonNegativeInt", "PositiveFloat", "PositiveInt",
           "check_fields", "field_docs", "load_config_file", "override", "parse_assignments", "write_config_file"]

PositiveInt = Annotated[int, positive_int]  # 1..MAX_COUNT (10**9): counts, sizes
NonNegativeInt = Annotated[int, non_negative_int]  # 0..MAX_SEED (2**32 - 1): seeds, intervals where 0 disables
PositiveFloat = Annotated[float, positive_float]  # > 0: rates, floors
NonNegativeFloat = Annotated[float, non_negative_float]  # >= 0: weights, noise levels

C = TypeVar("C")
_CONFIG_DEST = "config file"  # the namespace name of --config (not a valid field name, so never a clash)


class ConfigError(ValueError):
    """A value, key or file that the config cannot take; the message names it and what is accepted."""


_INT64 = 2**63 - 1


def _integer(text: str) -> int:
    """A plain ``int`` field: any integer a 64-bit signed integer holds."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if abs(value) > _INT64:
        raise argparse.ArgumentTypeError(f"expected an integer of at most 64 bits, got {text!r}")
    return value


def _text(text: str) -> str:
    return text


_PLAIN = {bool: strict_bool, int: _integer, float: finite_float, str: _text}
_KIND_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


@dataclasses.dataclass(frozen=True)
class _Field:
    """A config field as the command line and files see it."""

    name: str
    kind: type  # bool, int, float or str: the field's, or its items' for a tuple
    parse: Callable[[str], Any]  # text -> validated value (one item for a tuple)
    is_tuple: bool
    default: Any
    doc: str

    def value(self, text: str) -> Any:
        """A command-line value: one text, or comma-separated items for a tuple."""
        if not self.is_tuple:
            return self.parse(text)
        return tuple(self.parse(part.strip()) for part in text.split(",") if part.strip())

    def check(self, value: Any) -> Any:
        """A typed value (from a file or Python) checked as its type, then validated as its text would be."""
        if not self.is_tuple:
            return self._check_one(value)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{self.name}: expected a list (items: {_KIND_NAMES[self.kind]}), got {value!r}")
        return tuple(self._check_one(item) for item in value)

    def _check_one(self, value: Any) -> Any:
        kind = self.kind
        if kind is bool:
            ok, text = isinstance(value, bool), str(value).lower()
        elif kind is str:
            ok, text = isinstance(value, str), value
        else:  # numbers.Integral / Real take numpy's scalars too; a bool is not a number here
            ok = isinstance(value, numbers.Integral if kind is int else numbers.Real) and not isinstance(value, bool)
            try:
                text = repr(kind(value)) if ok else ""
            except OverflowError:  # an integer beyond a float's range, e.g. 10**400 for a float field
                raise ConfigError(f"{self.name}: expected a finite number, got an integer of "
                                  f"{len(str(abs(value)))} digits") from None
        if not ok:
            raise ConfigError(f"{self.name}: expected {_KIND_NAMES[kind]}, got {value!r}")
        try:
            return self.parse(text)
        except argparse.ArgumentTypeError as err:
            raise ConfigError(f"{self.name}: {err}") from None


def _scalar(hint: Any, where: str) -> tuple[type, Callable[[str], Any]]:
    """(base type, validator) of a scalar annotation: ``int``, or ``Annotated[int, positive_int]``."""
    validator = None
    if typing.get_origin(hint) is Annotated:
        hint, *extras = typing.get_args(hint)
        validator = next((e for e in reversed(extras) if callable(e)), None)
    if hint not in _PLAIN:
        raise TypeError(f"{where}: a config field is bool, int, float, str or a tuple of those, not {hint}")
    return hint, validator or _PLAIN[hint]


@functools.cache
def _fields(cls: type) -> tuple[_Field, ...]:
    hints, docs = typing.get_type_hints(cls, include_extras=True), field_docs(cls)
    out = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        hint, where = hints[f.name], f"{cls.__name__}.{f.name}"
        is_tuple = typing.get_origin(hint) is tuple
        if is_tuple:
            args = typing.get_args(hint)
            if len(args) != 2 or args[1] is not Ellipsis:
                raise TypeError(f"{where}: a tuple field is tuple[X, ...], not {hint}")
            hint = args[0]
        kind, parse = _scalar(hint, where)
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        out.append(_Field(f.name, kind, parse, is_tuple, default, docs.get(f.name, "")))
    return tuple(out)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in the class body: the comment on its line(s) and the comment-only lines right below
    (a blank line or code ends it). Empty where the source cannot be read."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}
    code: set[int] = set()
    skip = (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER)
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#").strip()
        elif token.type not in skip:
            code.update(range(token.start[0], token.end[0] + 1))
    docs = {}
    for node in ast.parse(source).body[0].body:
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            lines = [*range(node.lineno, node.end_lineno + 1)]
            while lines[-1] + 1 in comments and lines[-1] + 1 not in code:
                lines.append(lines[-1] + 1)
            docs[node.target.id] = " ".join(comments[n] for n in lines if n in comments)
    return docs


def check_fields(config: object) -> None:
    """Check every field of a config dataclass as its type and validator say (a config's ``__post_init__`` calls
    it); lists become tuples and numpy scalars plain numbers. Raises :class:`ConfigError` naming the field."""
    for f in _fields(type(config)):
        value = getattr(config, f.name)
        checked = f.check(value)
        if checked is not value:
            object.__setattr__(config, f.name, checked)  # works on frozen dataclasses too


def override(config: C, changes: Mapping[str, Any]) -> C:
    """``config`` with ``changes`` ({field: value}) on top, each value checked by its field's validator, as a
    file's would be (an unknown field is a :class:`ConfigError` naming the close ones). Presets use it: overrides
    are typed mappings, never flag strings.

    >>> from svae_torchrl.cvae.config import TrainConfig
    >>> override(TrainConfig(), {"lr": 5e-3, "batch_size": 32}).batch_size
    32
    """
    cls = type(config)
    known = [f.name for f in _fields(cls)]
    for key in changes:
        if key not in known:
            raise ConfigError(_unknown(key, known))
    return _layered(cls, [dict(changes)], config)


def parse_assignments(cls: type, assignments: Sequence[str]) -> dict[str, Any]:
    """``["lr=5e-3", "subskills=kick,spin"]`` as {field: value}, each text read by its field's parser, as its
    ``--flag`` would be (the command-line form of :func:`override`'s mapping)."""
    fields = {f.name: f for f in _fields(cls)}
    values: dict[str, Any] = {}
    for text in assignments:
        key, sep, value = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"expected KEY=VALUE, got {text!r}")
        if key not in fields:
            raise ConfigError(_unknown(key, list(fields)))
        try:
            values[key] = fields[key].value(value)
        except argparse.ArgumentTypeError as err:
            raise ConfigError(f"{key}: {err}") from None
    return values


def _unknown(key: str, known: Sequence[str], prefix: str = "") -> str:
    close = difflib.get_close_matches(key, known, n=3)
    hint = f"; did you mean {', '.join(prefix + c for c in close)}?" if close else ""
    return f"unknown config key {prefix}{key}{hint} (keys: {', '.join(known)})"


def load_config_file(cls: type, path: str | os.PathLike) -> dict[str, Any]:
    """The checked values of a JSON (``.json``) or TOML (``.toml``) file of ``cls`` fields; unknown keys, wrong
    types and out-of-range values are a :class:`ConfigError` naming the file and the key."""
    path = Path(path)
    readers = {".json": functools.partial(json.loads, parse_int=_json_int), ".toml": tomllib.loads}
    if path.suffix.lower() not in readers:
        raise ConfigError(f"{path}: a config file is .json or .toml")
    try:
        fd, _ = open_regular(path)  # non-blocking: a FIFO is refused, not waited on
        with os.fdopen(fd, "rb") as f:
            values = readers[path.suffix.lower()](f.read().decode())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except CorruptFileError as err:
        raise ConfigError(str(err)) from None
    except (ValueError, RecursionError) as err:  # JSONDecodeError, TOMLDecodeError, UnicodeDecodeError, depth
        raise ConfigError(f"{path}: not a valid {path.suffix[1:].upper()} file ({err})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected an object of config keys, got {type(values).__name__}")
    fields = {f.name: f for f in _fields(cls)}
    for key in values:
        if key not in fields:
            raise ConfigError(f"{path}: {_unknown(key, list(fields))}")
    try:
        return {key: fields[key].check(value) for key, value in values.items()}
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def _json_int(text: str) -> int | float:
    """A JSON integer; one of more than 4000 digits (beyond Python's conversion limit) as a float, refused later."""
    return int(text) if len(text) <= 4000 else float(text)


def write_config_file(config: object, path: str | os.PathLike) -> Path:
    """Write every field of ``config`` as a JSON file (its folder made if need be) that ``--config`` reads back
    to an equal config."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({f.name: getattr(config, f.name) for f in _fields(type(config))}, indent=1)
                      + "\n")
    return path


def _layered(cls: type[C], layers: Sequence[Mapping[str, Any]], base: C | None) -> C:
    """``base`` (default: the defaults) with each layer's values on top. A field named in the class's
    ``FOLLOWS`` ({field: leader}) goes back to its default when a layer sets its leader but not it (a new complex
    skill brings its own subskills)."""
    follows: Mapping[str, str] = getattr(cls, "FOLLOWS", {})
    values = {} if base is None else {f.name: getattr(base, f.name) for f in _fields(cls)}
    for layer in layers:
        for field, leader in follows.items():
            if leader in layer and field not in layer:
                values.pop(field, None)
        values.update(layer)
    try:
        return cls(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as err:  # values valid one by one but not together
        raise ConfigError(str(err)) from None


class ConfigParser(argparse.ArgumentParser, Generic[C]):
    """An ``ArgumentParser`` with a flag per field of the dataclass ``config_class`` (``--name``, snake_case as
    the field) and ``--config FILE``. Add other options as usual; :meth:`parse`
    returns the config and a namespace of those."""

    def __init__(self, config_class: type[C], **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)  # --ste is not --steps
        kwargs.setdefault("usage", "%(prog)s [-h] [--config FILE] [--key value ...]")  # --help lists the keys
        super().__init__(**kwargs)
        self.config_class = config_class
        self.add_argument("--config", dest=_CONFIG_DEST, metavar="FILE", type=Path,
                          help="a JSON or TOML file of config keys (the flags given with it override them)")
        group = self.add_argument_group(f"{config_class.__name__} fields")
        for f in _fields(config_class):
            shown = (",".join(map(str, f.default)) or '""') if f.is_tuple else json.dumps(f.default)
            if f.kind is bool and not f.is_tuple:
                kind = {"nargs": "?", "const": True, "type": f.parse, "metavar": "true|false"}
            else:
                kind = {"type": f.value, "metavar": f.kind.__name__.upper() + (",..." if f.is_tuple else "")}
            help_text = f"{f.doc} (default: {shown})".lstrip().replace("%", "%%")
            group.add_argument(f"--{f.name}", dest=f.name, default=argparse.SUPPRESS, help=help_text, **kind)

    def error(self, message: str) -> typing.NoReturn:
        """Raise instead of exiting, so that in-process callers get a :class:`ConfigError`."""
        raise ConfigError(message)

    def parse(self, argv: Sequence[str], base: C | None = None) -> tuple[C, argparse.Namespace]:
        """(the config: ``base`` or the defaults, then ``--config FILE``'s values, then the flags given; the other
        options). Raises :class:`ConfigError` for any usage error."""
        namespace, unknown = self.parse_known_args(list(argv))
        if unknown:
            token = next((t for t in unknown if t.startswith("-")), None)
            if token is None:
                raise ConfigError(f"expected --key value, got {unknown[0]!r}")
            raise ConfigError(_unknown(token.lstrip("-").split("=", 1)[0],
                                       [f.name for f in _fields(self.config_class)], "--"))
        given = vars(namespace)
        flags = {f.name: given.pop(f.name) for f in _fields(self.config_class) if f.name in given}
        path = given.pop(_CONFIG_DEST, None)
        layers = [load_config_file(self.config_class, path)] if path is not None else []
        return _layered(self.config_class, [*layers, flags], base), namespace

    def parse_or_exit(self, argv: Sequence[str]) -> tuple[C, argparse.Namespace]:
        """:meth:`parse`, with a usage error printed as argparse prints one (exit 2)."""
        try:
            return self.parse(argv)
        except ConfigError as err:
            argparse.ArgumentParser.error(self, str(err))
