"""Reading the JSON files of dataset formats, with errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import InputError


def read_json(path: Path, what: str):
    """Parsed JSON of ``path``; InputError naming the file when it is unreadable or malformed.

    ``what`` names the content in the message ("table", "labels").
    """
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise InputError(path, f"malformed JSON ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"cannot read {what}: {e}") from None
