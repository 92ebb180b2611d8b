"""What every ``avfleet`` command shares: the user-facing error, ``--set`` parsing, and options
generated from a config dataclass (so that the dataclass is the one source of each setting)."""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit code 2."""


def parse_sets(items: list[str]) -> dict:
    """``--set FIELD=VALUE`` options to a dict; VALUE is JSON when it parses as JSON, else a string."""
    import json

    out = {}
    for item in items:
        if "=" not in item:
            raise CommandError(f"--set expects FIELD=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_options(p: argparse.ArgumentParser, cls: type) -> None:
    """One option per field of the dataclass ``cls``: its name with dashes, its type, its default and
    the help text from the field's metadata (``cli=False`` in the metadata leaves a field out). A
    bool field gets --name / --no-name; an optional one (``X | None``) takes an X."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        if not meta.pop("cli", True):
            continue
        kind = hints[f.name]
        if isinstance(kind, types.UnionType):
            kind = next(a for a in typing.get_args(kind) if a is not type(None))
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default
        help_text = meta.pop("help", "")
        if not meta.get("required") and default is not None:
            help_text += f" (default {default})"
        if kind is bool:
            p.add_argument(_option(f.name), action=argparse.BooleanOptionalAction, default=default, help=help_text,
                           **meta)
        else:
            p.add_argument(_option(f.name), type=kind, default=default, help=help_text, **meta)


def config_from_args(cls: type, args: argparse.Namespace, **values):
    """``cls`` built from the options ``add_config_options`` added, plus ``values`` for the fields
    kept off the command line; a ValueError of its validation (naming a ``field``) is a CommandError
    naming the option."""
    kwargs = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if f.metadata.get("cli", True)}
    try:
        return cls(**kwargs, **values)
    except ValueError as e:
        name = getattr(e, "field", None)
        message = getattr(e, "message", str(e))
        raise CommandError(f"{_option(name)}: {message}" if name else str(e)) from None
