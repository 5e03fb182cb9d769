"""MkDocs hooks (``hooks:`` in mkdocs.yml): the config reference is generated at build time."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gen_config_reference import MARKER, reference_markdown  # noqa: E402


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "config.md":
        if MARKER not in markdown:
            raise ValueError(f"docs/config.md lost its marker {MARKER!r}")
        return markdown.replace(MARKER, reference_markdown())
    return markdown
