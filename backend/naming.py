"""Names that become folder names (datasets, exports, runs, studies): one safe form, checked once.

A safe name is one path component: it starts with a letter or digit and holds only letters,
digits and ``_ . + -``, so ``..``, ``/`` and absolute paths can never leave their parent folder.
"""

from __future__ import annotations

import re

from tactilab.backend.errors import Invalid

MAX_NAME_CHARS = 128
SAFE_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$"
_SAFE_NAME = re.compile(SAFE_NAME_PATTERN)


def is_safe_name(name: str) -> bool:
    return isinstance(name, str) and 0 < len(name) <= MAX_NAME_CHARS and _SAFE_NAME.fullmatch(name) is not None


def checked_name(name: str, field: str) -> str:
    """``name`` if it is a safe folder name, else Invalid naming ``field``."""
    if not is_safe_name(name):
        shown = name if isinstance(name, str) and len(name) <= 40 else f"{str(name)[:40]}…"
        raise Invalid(
            f"{field}: {shown!r} is not a safe name: 1-{MAX_NAME_CHARS} letters, digits, '_', '.', '+' or '-', "
            "starting with a letter or digit",
            field=field,
        )
    return name
