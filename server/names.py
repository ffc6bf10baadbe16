"""Identity names: how they are cleaned, checked and compared.

Names are stored in Unicode NFC and are unique under :func:`name_key` (the case-folded NFC
form), so "José" in NFC and in NFD, or "Alice" and "alice", are one name.
"""

from __future__ import annotations

import unicodedata

from activeface.server.errors import InvalidName

MAX_NAME_LENGTH = 100

# The scripts whose letters look alike ("a" in Latin and Cyrillic, "o" in all three): a name's
# letters from one of these must not be mixed with letters of any other script.
_CONFUSABLE_SCRIPTS = ("LATIN", "CYRILLIC", "GREEK")


def name_key(name: str) -> str:
    """What names are compared by: the case-folded NFC form of the stripped name.

    Case folding can leave a decomposed sequence, so the folded text is put in NFC again.
    """
    return unicodedata.normalize("NFC", unicodedata.normalize("NFC", name.strip()).casefold())


def _letter_script(ch: str) -> str:
    """LATIN, CYRILLIC or GREEK from the character's Unicode name, else OTHER."""
    script = unicodedata.name(ch, "").split(" ", 1)[0]
    return script if script in _CONFUSABLE_SCRIPTS else "OTHER"


def _check_scripts(name: str) -> None:
    """Refuse letters (categories L*) of Latin, Cyrillic or Greek mixed with another script's."""
    letters: dict[str, list[str]] = {}
    for ch in name:
        if unicodedata.category(ch).startswith("L"):
            letters.setdefault(_letter_script(ch), []).append(ch)
    if len(letters) < 2 or not set(letters) & set(_CONFUSABLE_SCRIPTS):
        return
    label = {"LATIN": "Latin", "CYRILLIC": "Cyrillic", "GREEK": "Greek", "OTHER": "another script"}
    # Show the letters of the rarer script: usually the look-alike that slipped into the name.
    ordered = sorted(letters, key=lambda script: (-len(letters[script]), script))
    odd = ordered[-1]
    odd_letters = list(dict.fromkeys(letters[odd]))
    shown = ", ".join(f"{ch!r} U+{ord(ch):04X}" for ch in odd_letters)
    verb = ("is" if len(odd_letters) == 1 else "are") + (" of" if odd == "OTHER" else "")
    raise InvalidName(
        "the identity name mixes letters of different scripts, "
        f"{' and '.join(label[script] for script in ordered)} ({shown} {verb} {label[odd]}). "
        "Latin, Cyrillic and Greek letters look alike, so a name must not mix them with each "
        "other or with letters of any other script"
    )


def validate_name(name: str) -> str:
    """The identity name in NFC, stripped of surrounding whitespace; raises InvalidName for a
    control, format or unassigned character anywhere (a tab or a newline included), an empty
    or long name, or letters of Latin, Cyrillic or Greek mixed with another script's."""
    normalized = unicodedata.normalize("NFC", name)
    # Checked before stripping: str.strip() also removes control characters (U+001C-U+001F,
    # U+0085), which would let "\x1fAlice" through as "Alice".
    if any(unicodedata.category(ch).startswith("C") for ch in normalized):
        raise InvalidName("the identity name contains control or unassigned characters")
    cleaned = normalized.strip()
    if not cleaned:
        raise InvalidName("the identity name is empty")
    if len(cleaned) > MAX_NAME_LENGTH:
        raise InvalidName(f"the identity name is longer than {MAX_NAME_LENGTH} characters")
    _check_scripts(cleaned)
    return cleaned
