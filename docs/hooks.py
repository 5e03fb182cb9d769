"""MkDocs hooks (``hooks:`` in mkdocs.yml): the committed config reference must match the code."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from gen_config_reference import committed_reference, reference_markdown  # noqa: E402


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri == "config.md" and committed_reference(markdown) != reference_markdown().strip("\n"):
        raise ValueError("docs/config.md's tables differ from aci/config.py: run "
                         "python docs/gen_config_reference.py --write")
    return markdown
