"""Glue between typed settings objects and CLI flags: flags given on the command line win."""

from __future__ import annotations

import argparse
from typing import TypeVar

from pydantic import ValidationError
from pydantic_settings import BaseSettings

from activeface.errors import CommandError

SettingsT = TypeVar("SettingsT", bound=BaseSettings)


def settings_from_args(settings_type: type[SettingsT], args: argparse.Namespace) -> SettingsT:
    """``settings_type`` from its env variables, overridden by the flags set in ``args``.

    A flag overrides a field when its dest is the field's name and its value is not None, so
    flags are declared with ``default=None``. A value out of its field's bounds (a flag's or an
    ``ACTIVEFACE_*`` variable's) is a :class:`CommandError` naming the field, in one line.
    """
    given = {
        name: value
        for name, value in vars(args).items()
        if name in settings_type.model_fields and value is not None
    }
    try:
        return settings_type(**given)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in e['loc']) or 'settings'}: {e['msg']}"
            for e in error.errors()
        )
        raise CommandError(f"bad setting: {problems}") from None
