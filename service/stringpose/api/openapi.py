"""The API's OpenAPI document, canonical (sorted keys), for the schema snapshot test.

Regenerate the snapshot after an intended API change:

    .venv/bin/python -m stringpose.api.openapi tests/unit/openapi_snapshot.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ..config import Settings


def openapi_document() -> dict:
    from .app import create_app

    return create_app(Settings()).openapi()


def openapi_text() -> str:
    return json.dumps(openapi_document(), indent=1, sort_keys=True) + "\n"


if __name__ == "__main__":
    text = openapi_text()
    if len(sys.argv) > 1:
        Path(sys.argv[1]).write_text(text)
        print(f"wrote {sys.argv[1]} ({len(text)} bytes)")
    else:
        sys.stdout.write(text)
