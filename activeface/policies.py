"""The policies shipped with activeface, and ``activeface models list|path``.

They are ``models/`` in the source tree, installed as the package data of ``activeface.models``
(so ``pip install 'activeface[edge]'`` brings them): one ONNX file per policy and variant
(``policy-setup1.onnx``, ``policy-setup1.int8.onnx``, ...) beside its model card
(``policy-setup1.json``, :mod:`activeface.model_card`). A shipped policy is named by its file
name without ``.onnx``, with or without the ``policy-`` prefix: ``policy-setup2``, ``setup2``,
``setup2.int8``. Nothing heavy is imported here (the command line is built from it).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, Field

from activeface.config import JsonOutput, cli
from activeface.errors import ActivefaceError
from activeface.model_card import MAX_CARD_BYTES, card_path_for

_PREFIX = "policy-"


class UnknownPolicy(ActivefaceError, ValueError):
    """A name that is no shipped policy."""


@dataclass(frozen=True)
class ShippedPolicy:
    """One shipped ONNX file: ``name`` (file name without ``.onnx``), its absolute ``path``,
    ``bytes`` on disk, and from its model card ``card`` (file name), ``setup`` and ``sha256``
    (None where the card is missing, unreadable or does not list the file)."""

    name: str
    path: Path
    bytes: int
    card: str
    setup: int | None
    sha256: str | None


def shipped_dir() -> Path:
    """The absolute directory of the installed ``activeface.models`` package."""
    import activeface.models

    return Path(activeface.models.__file__).resolve().parent


def _card(path: Path) -> dict[str, Any]:
    """The model card at ``path``, or {} when it is missing, too large or not a JSON object."""
    try:
        if path.stat().st_size > MAX_CARD_BYTES:
            return {}
        loaded = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return loaded if isinstance(loaded, dict) else {}


def shipped_policies() -> list[ShippedPolicy]:
    """Every shipped ONNX file, by name."""
    policies = []
    for path in sorted(shipped_dir().glob("*.onnx"), key=lambda p: p.name.removesuffix(".onnx")):
        card_path = card_path_for(path)
        card = _card(card_path)
        files = card.get("files")
        listed = files.get(path.name) if isinstance(files, dict) else None
        sha256 = listed.get("sha256") if isinstance(listed, dict) else None
        setup = card.get("setup")
        policies.append(
            ShippedPolicy(
                name=path.name.removesuffix(".onnx"),
                path=path,
                bytes=path.stat().st_size,
                card=card_path.name,
                setup=setup if isinstance(setup, int) else None,
                sha256=sha256 if isinstance(sha256, str) else None,
            )
        )
    return policies


def shipped_policy(name: str) -> Path:
    """The absolute path of the shipped policy ``name`` (``setup2``, ``policy-setup2.int8``,
    with or without ``.onnx``); :class:`UnknownPolicy` naming the shipped ones otherwise."""
    wanted = name.removesuffix(".onnx")
    if not wanted.startswith(_PREFIX):
        wanted = _PREFIX + wanted
    policies = shipped_policies()
    for policy in policies:
        if policy.name == wanted:
            return policy.path
    names = ", ".join(p.name.removeprefix(_PREFIX) for p in policies) or "none"
    raise UnknownPolicy(f"no shipped policy named {name!r} (shipped: {names})")


def resolve_optional_policy(value: Path | None) -> Path | None:
    """A policy setting's file (a pydantic validator): ``value`` itself where it is a file or
    names one in a folder (an absent one is reported when the edge loads it), else the shipped
    policy it names (:class:`UnknownPolicy`, a ValueError, for a name that is neither)."""
    if value is None or value.is_file() or len(value.parts) != 1:
        return value
    return shipped_policy(str(value))


# -- activeface models list | path -----------------------------------------------------------


class ModelsListOptions(JsonOutput):
    """``activeface models list``."""


class ModelsPathOptions(BaseModel):
    """``activeface models path NAME``."""

    name: str = Field(
        description="A shipped policy: setup1, setup2, setup2.int8, ... (models list).",
        json_schema_extra=cli(positional=True),
    )


def register(actions: Any) -> None:
    """``list`` and ``path`` under ``activeface models`` (``actions``: its subparsers)."""
    from activeface.config import add_command

    add_command(
        actions, "list", "the shipped policies: name, setup, file, bytes, sha256 (model card)",
        run_list, ModelsListOptions,
    )  # fmt: skip
    add_command(
        actions, "path", "the absolute path of a shipped policy (for --policy elsewhere)",
        run_path, ModelsPathOptions,
    )  # fmt: skip


def run_list(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args

    options = options_from_args(ModelsListOptions, args)
    policies = shipped_policies()
    if options.json_output:
        rows = [{**asdict(p), "path": str(p.path)} for p in policies]
        print(json.dumps({"dir": str(shipped_dir()), "policies": rows}))
        return 0
    print(f"{shipped_dir()}:")
    header = ("name", "setup", "bytes", "card", "sha256 (model card)")
    rows_text = [
        (p.name, str(p.setup or "-"), str(p.bytes), p.card, p.sha256 or "-") for p in policies
    ]
    widths = [max(len(row[i]) for row in (header, *rows_text)) for i in range(len(header))]
    for row in (header, *rows_text):
        cells = (cell.ljust(width) for cell, width in zip(row, widths, strict=True))
        print("  ".join(cells).rstrip())
    return 0


def run_path(args: argparse.Namespace) -> int:
    from activeface.config import options_from_args

    print(shipped_policy(options_from_args(ModelsPathOptions, args).name))
    return 0
