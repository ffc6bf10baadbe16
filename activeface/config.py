"""One declaration per option: a command's options are one typed model, and its flags are made
from the model's fields.

A field ``max_steps`` is the flag ``--max-steps``; its type gives the flag's (``Literal``:
choices; ``list``: one or more values; ``bool``: ``--x/--no-x``), its description and default
the help. Flags default to None, so a flag not given leaves the field to the model's
environment variable and then to its default. A field may carry command-line extras
(:func:`cli`): older flag names kept as aliases, a repeated flag for a list, a metavar, a
positional argument, or no flag (set by the command itself). Secrets (``SecretStr``) get no
flag: they come from the environment.

The long-running processes (server, edge, simulated drone, demo, the HTTP clients) have
settings models (pydantic-settings): each field is also the variable ``ACTIVEFACE_<FIELD>``
(the demo's ``ACTIVEFACE_DEMO_<FIELD>``), a flag given wins over it. The one-shot commands'
options (train, eval, caches, people, benchmarks) are plain models, from flags only: library code
builds them too, and a variable left in a shell must not change a training run or a table.
"""

from __future__ import annotations

import argparse
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

from pydantic import BaseModel, Field, SecretStr, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined
from pydantic_settings import BaseSettings

from activeface.errors import CommandError

ModelT = TypeVar("ModelT", bound=BaseModel)

#: What a recognition service URL must look like (a scheme httpx speaks and a host).
SERVER_URL_PATTERN = r"^https?://[^\s/]+"


def cli(
    *,
    aliases: Iterable[str] = (),
    repeat: bool = False,
    metavar: str | None = None,
    positional: bool = False,
    parse: Callable[[str], Any] | None = None,
    bare: str | None = None,
    internal: bool = False,
) -> dict[str, Any]:
    """A field's command-line extras, for ``Field(json_schema_extra=cli(...))``: ``aliases``,
    older flag names that still work; ``repeat``, a list given one flag per item (``--x A --x
    B``) instead of ``--x A B``; ``positional``, an argument without a flag; ``parse``, the
    flag's text to a value (argparse's ``type``); ``bare``, the value of the flag given alone;
    ``internal``, no flag: the command sets it itself."""
    return {
        "cli": {
            "aliases": list(aliases), "repeat": repeat, "metavar": metavar,
            "positional": positional, "parse": parse, "bare": bare, "internal": internal,
        }
    }  # fmt: skip


def _extras(field: FieldInfo) -> dict[str, Any]:
    extra = field.json_schema_extra
    found = extra.get("cli") if isinstance(extra, dict) else None
    return dict(found) if isinstance(found, dict) else {}


def flag_name(name: str) -> str:
    """The flag of the field ``name``."""
    return "--" + name.replace("_", "-")


def _unwrap_optional(annotation: Any) -> Any:
    if get_origin(annotation) in (typing.Union, types.UnionType):
        members = [a for a in get_args(annotation) if a is not type(None)]
        if len(members) == 1:
            return members[0]
    return annotation


def flag_fields(model: type[BaseModel]) -> dict[str, FieldInfo]:
    """The fields of ``model`` that have a flag (every field but secrets and internal ones)."""
    return {
        name: field
        for name, field in model.model_fields.items()
        if _unwrap_optional(field.annotation) is not SecretStr
        and not _extras(field).get("internal")
    }


def _type_and_choices(annotation: Any) -> dict[str, Any]:
    if get_origin(annotation) is Literal:
        values = get_args(annotation)
        if isinstance(values[0], str):
            return {"choices": list(values)}
        return {"type": type(values[0]), "choices": list(values)}
    if annotation in (int, float, Path):
        return {"type": annotation}
    return {}


def field_default(field: FieldInfo) -> Any:
    """The value a field takes when nothing sets it (None for a required field)."""
    if field.default_factory is not None:
        return field.default_factory()  # type: ignore[call-arg]
    return None if field.default is PydanticUndefined else field.default


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return f"{value[0]}x{value[1]}"  # a size
    if isinstance(value, list | tuple):
        return " ".join(map(str, value)) or "none"
    return str(value)


def parse_size(text: str) -> tuple[int, int]:
    """``WIDTHxHEIGHT`` (pixels) as (width, height)."""
    width, _, height = text.lower().partition("x")
    try:
        return int(width), int(height)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def field_help(name: str, field: FieldInfo) -> str:
    """A flag's help: the field's description and its default."""
    text = (field.description or name.replace("_", " ")).rstrip(".")
    default = field_default(field)
    if field.is_required():
        text += " (required)"
    elif default is not None:
        text += f" (default: {_shown(default)})"
    return text.replace("%", "%%")


def add_flags(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    model: type[BaseModel],
    *,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
) -> None:
    """One flag per field of ``model`` (``only`` those, less ``skip``), each defaulting to None."""
    fields = flag_fields(model)
    skipped = set(skip)
    for name in list(only) if only is not None else list(fields):
        if name in skipped:
            continue
        field = fields[name]
        extras = _extras(field)
        annotation = _unwrap_optional(field.annotation)
        kwargs: dict[str, Any] = {"help": field_help(name, field)}
        if extras.get("metavar"):
            kwargs["metavar"] = extras["metavar"]
        if extras.get("parse") is not None:
            kwargs["type"] = extras["parse"]
        elif annotation is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif get_origin(annotation) in (list, tuple):
            kwargs.update(_type_and_choices(get_args(annotation)[0]))
            if extras.get("repeat"):
                kwargs["action"] = "append"
            else:
                kwargs["nargs"] = "+"
        else:
            kwargs.update(_type_and_choices(annotation))
        if extras.get("bare") is not None:
            kwargs.update(nargs="?", const=extras["bare"])
        if extras.get("positional"):
            if "nargs" not in kwargs and not field.is_required():
                kwargs["nargs"] = "?"
            parser.add_argument(name, **kwargs)
            continue
        parser.add_argument(
            flag_name(name), *extras.get("aliases", []), dest=name, default=None, **kwargs
        )


def add_command(
    subparsers: Any,
    name: str,
    help_text: str,
    run: Callable[[argparse.Namespace], int],
    *models: type[BaseModel],
    **defaults: Any,
) -> argparse.ArgumentParser:
    """The subcommand ``name``: its flags from ``models`` (:func:`add_flags`), running ``run``;
    ``defaults``: more values it sets (``options``, the models, is set here)."""
    parser: argparse.ArgumentParser = subparsers.add_parser(name, help=help_text)
    for model in models:
        add_flags(parser, model)
    parser.set_defaults(run=run, options=models[0] if len(models) == 1 else models, **defaults)
    return parser


def options_from_args(model: type[ModelT], args: argparse.Namespace) -> ModelT:
    """``model`` from the flags set in ``args`` (those whose dest is a field's name and whose
    value is not None) over, for a settings model, its environment variables. A bad value (a
    flag's or a variable's) or a missing one is a :class:`CommandError` naming the field, in
    one line."""
    given = {
        name: value
        for name, value in vars(args).items()
        if name in model.model_fields and value is not None
    }
    try:
        return model(**given)
    except ValidationError as error:
        settings = issubclass(model, BaseSettings)  # a value may come from a variable: its field

        def where(location: tuple[int | str, ...]) -> str:
            name = ".".join(str(part) for part in location) or "options"
            return name if settings or name not in model.model_fields else flag_name(name)

        errors = error.errors()
        missing = [where(e["loc"]) for e in errors if e["type"] == "missing"]
        problems = "; ".join(
            ([f"missing {', '.join(missing)}"] if missing else [])
            + [f"{where(e['loc'])}: {e['msg']}" for e in errors if e["type"] != "missing"]
        )
        raise CommandError(f"bad {'setting' if settings else 'option'}: {problems}") from None


def forwarded_flags(
    model: type[BaseModel],
    values: argparse.Namespace | Mapping[str, Any],
    names: Iterable[str] | None = None,
) -> tuple[str, ...]:
    """The flags of ``names`` (default: every one in ``values``) whose value is set (not None),
    as the command line of another process whose settings are ``model`` (a benchmark's
    ``activeface server``, the demo's sim and edge). Each name must be a field of ``model``,
    so a renamed field fails here and not as an unknown flag in a child's log."""
    given = vars(values) if isinstance(values, argparse.Namespace) else values
    words: list[str] = []
    for name in given if names is None else names:
        if name not in model.model_fields:
            raise ValueError(f"{model.__name__} has no field {name!r}")
        value = given.get(name)
        if value is None:
            continue
        flag = flag_name(name)
        if isinstance(value, bool):
            words.append(flag if value else "--no-" + flag[2:])
        elif isinstance(value, list | tuple):
            repeat = _extras(model.model_fields[name]).get("repeat")
            words += [f"{flag}={v}" for v in value] if repeat else [flag, *map(str, value)]
        else:
            words.append(f"{flag}={value}")
    return tuple(words)


class JsonOutput(BaseModel):
    """The ``--json`` switch of the commands that print a report."""

    json_output: bool = Field(
        default=False,
        description="Print one JSON object.",
        json_schema_extra=cli(aliases=["--json"]),
    )
