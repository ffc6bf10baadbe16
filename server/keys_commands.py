"""``activeface keys add|list|revoke|rotate``: the server's scoped API keys in its keys file.

A new key is printed once, on stdout, and only its hash is stored; a running server (and every
replica that shares the file) takes a change on its next request, without a restart.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from activeface.config import JsonOutput, cli
from activeface.paths import default_data_dir
from activeface.server.keys import KeysFile, Scope


class KeysFileSettings(BaseSettings):
    """Where the keys file is: the server's own settings (``ACTIVEFACE_DATA_DIR``,
    ``ACTIVEFACE_KEYS_FILE``), so that the command and the server agree."""

    model_config = SettingsConfigDict(env_prefix="ACTIVEFACE_", extra="ignore")

    data_dir: Path = Field(
        default_factory=default_data_dir, description="The server's data directory."
    )
    keys_file: Path | None = Field(
        default=None, description="The server's keys file; default data_dir/keys.json."
    )

    @property
    def keys_path(self) -> Path:
        return self.keys_file or self.data_dir / "keys.json"


class KeysAddOptions(BaseModel):
    name: str = Field(description="The key's name (what list shows, revoke and rotate take).")
    scope: Scope = Field(
        description="recognize: an edge (identify, detect, telemetry); view: the dashboard; "
        "metrics: Prometheus; admin: everything, the gallery included."
    )


class KeyNameOptions(BaseModel):
    name: str = Field(description="The key's name.", json_schema_extra=cli(positional=True))


def register(subparsers: Any) -> None:
    from activeface.config import add_command

    keys = subparsers.add_parser("keys", help="the recognition service's scoped API keys")
    actions = keys.add_subparsers(dest="keys_action", required=True, metavar="ACTION")
    for name, help_text, run, model in (
        ("add", "a new key of one scope, printed once (only its hash is stored)", run_add,
         KeysAddOptions),
        ("list", "the keys' names, scopes and creation times (never a key)", run_list,
         JsonOutput),
        ("revoke", "remove a key: it stops working at once", run_revoke, KeyNameOptions),
        ("rotate", "a new key for a name, printed once; the old one stops working at once",
         run_rotate, KeyNameOptions),
    ):  # fmt: skip
        add_command(actions, name, help_text, run, model, KeysFileSettings)


def _path(args: argparse.Namespace) -> Path:
    from activeface.config import options_from_args

    return options_from_args(KeysFileSettings, args).keys_path


def run_add(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.server.keys import update_keys_file

    options = options_from_args(KeysAddOptions, args)
    made: list[str] = []

    def add(keys: KeysFile) -> KeysFile:
        changed, key = keys.with_key(options.name, options.scope)
        made.append(key)
        return changed

    update_keys_file(_path(args), add)
    print(made[0])
    return 0


def run_list(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.server.keys import read_keys_file

    options = options_from_args(JsonOutput, args)
    keys_file = read_keys_file(_path(args))
    rows = [
        {"name": r.name, "scope": r.scope, "created_at": r.created_at}
        for r in (keys_file.keys if keys_file else ())
    ]
    if options.json_output:  # one object, as --json says everywhere
        print(json.dumps({"keys_file": str(_path(args)), "keys": rows}, indent=2))
    else:
        for row in rows:
            print(f"{row['name']}\t{row['scope']}\t{row['created_at']}")
    return 0


def run_revoke(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.server.keys import update_keys_file

    name = options_from_args(KeyNameOptions, args).name
    update_keys_file(_path(args), lambda keys: keys.without_key(name))
    return 0


def run_rotate(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args
    from activeface.errors import CommandError
    from activeface.server.keys import update_keys_file

    name = options_from_args(KeyNameOptions, args).name
    made: list[str] = []

    def rotate(keys: KeysFile) -> KeysFile:
        record = keys.named(name)
        if record is None:
            raise CommandError(f"no key named {name!r}")
        changed, key = keys.without_key(name).with_key(name, record.scope)
        made.append(key)
        return changed

    update_keys_file(_path(args), rotate)
    print(made[0])
    return 0
