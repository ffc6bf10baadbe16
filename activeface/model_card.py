"""Policy model cards: the JSON beside each exported ``.onnx``, and the check that binds them.

A card lists its ONNX files with their sha256 (``files``); each ONNX file carries, in its
``metadata_props``, ``card_sha256``: the digest of the card without its ``files`` section
(:func:`card_digest`; the files' digests cannot be part of what the files themselves hold).
:func:`load_verified_card` refuses a policy whose bytes are not the ones its card lists, and
:func:`check_card_metadata` one whose card was edited after export.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from activeface.digests import sha256_file
from activeface.errors import ActivefaceError

MAX_CARD_BYTES = 1 << 20


class PolicyCardError(ActivefaceError, ValueError):
    """A policy without a card, or one that does not match its card."""


def card_path_for(policy: Path) -> Path:
    """``policy-setup2.onnx`` and ``policy-setup2.int8.onnx`` share ``policy-setup2.json``."""
    name = policy.name.removesuffix(".onnx").removesuffix(".int8")
    return policy.with_name(name + ".json")


def card_digest(card: dict[str, Any]) -> str:
    """sha256 of the card's canonical JSON (sorted keys, no spaces) without ``files``."""
    body = {key: value for key, value in card.items() if key != "files"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def load_verified_card(policy: Path) -> dict[str, Any]:
    """The model card of ``policy`` after checking the file's sha256 against it (before the
    file reaches an ONNX parser); :class:`PolicyCardError` otherwise."""
    card_path = card_path_for(policy)
    if not policy.is_file():
        raise PolicyCardError(f"no policy file at {policy}")
    if not card_path.is_file():
        raise PolicyCardError(f"{policy.name} has no model card ({card_path.name}) beside it")
    if card_path.stat().st_size > MAX_CARD_BYTES:
        raise PolicyCardError(f"{card_path.name} is larger than {MAX_CARD_BYTES} bytes")
    try:
        loaded = json.loads(card_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise PolicyCardError(f"{card_path.name} is not a JSON model card: {error}") from None
    if not isinstance(loaded, dict) or not isinstance(loaded.get("files"), dict):
        raise PolicyCardError(f"{card_path.name} is not a model card (no files section)")
    card: dict[str, Any] = loaded
    listed = card["files"].get(policy.name)
    if not isinstance(listed, dict) or "sha256" not in listed:
        raise PolicyCardError(f"{policy.name} is not listed in its model card {card_path.name}")
    actual = sha256_file(policy)
    if actual != listed["sha256"]:
        raise PolicyCardError(
            f"{policy.name} does not match its model card {card_path.name}: sha256 "
            f"{actual[:16]}... where the card lists {str(listed['sha256'])[:16]}... "
            "(the file was changed, or the card belongs to another export)"
        )
    return card


def check_card_metadata(policy: Path, card: dict[str, Any], metadata: dict[str, str]) -> None:
    """:class:`PolicyCardError` unless the model's ``metadata_props`` name this card."""
    if metadata.get("card_sha256") != card_digest(card):
        raise PolicyCardError(
            f"{card_path_for(policy).name} was changed after {policy.name} was exported "
            "(its digest is not the card_sha256 the model's metadata holds)"
        )
