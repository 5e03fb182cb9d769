"""The documentation: the config reference is complete, pages are reachable, citations resolve.

The site itself is built with ``make docs`` (``mkdocs build --strict``), which ``.ci/run`` runs
after the tests; these checks need no MkDocs.
"""

from __future__ import annotations

import dataclasses
import re
import sys

import pytest
import yaml
from conftest import ROOT

sys.path.insert(0, str(ROOT / "docs"))

from gen_config_reference import (  # noqa: E402
    MARKER,
    dataclasses_of,
    field_docstrings,
    reference_markdown,
    sections,
)

import aci.config  # noqa: E402

DOCS = ROOT / "docs"


def test_every_config_field_has_a_docstring():
    missing = [f"{cls.__name__}.{f.name}" for cls in dataclasses_of(aci.config)
               for f in dataclasses.fields(cls) if not field_docstrings(cls).get(f.name)]
    assert not missing, f"config fields without a docstring (write one under each): {missing}"


def test_the_reference_lists_every_field_of_every_dataclass():
    text = reference_markdown(aci.config)
    documented = {cls for _, cls in sections(aci.config)}
    assert documented == set(dataclasses_of(aci.config))
    for path, cls in sections(aci.config):
        for f in dataclasses.fields(cls):
            key = f"{path}.{f.name}" if path else f.name
            row = next((line for line in text.splitlines() if line.startswith(f"| `{key}` |")),
                       None)
            assert row is not None, key
            doc = " ".join(field_docstrings(cls)[f.name].split())
            assert doc.split()[0].replace("``", "`") in row, key  # the meaning is in the row
    assert "| `solver.step_size` | `float` | `0.0005` |" in text
    assert "| `agents.N.critic.eta_c` | `float` | `20.0` |" in text
    assert MARKER in (DOCS / "config.md").read_text()


def test_the_reference_renders_code_with_pipes_as_written():
    """Python-Markdown's tables (MkDocs) split no cell at a pipe inside a code span and keep a
    backslash there literally: an escaped pipe inside code showed as ``\\|x\\|`` (issue 30)."""
    markdown = pytest.importorskip("markdown")
    html = markdown.markdown(reference_markdown(aci.config), extensions=["tables"])
    assert "\\|" not in html
    for code in ("|x|", "||x_i(T)||", "||gamma|| &gt; gamma_bar", "||Wa||"):
        assert f"<code>{code}</code>" in html, code
    rows = re.findall(r"<tr>(.*?)</tr>", html, re.S)
    assert len(rows) > 100 and all(row.count("<td>") in (0, 4) for row in rows)


def test_the_reference_lists_agent_defaults_among_the_top_level_keys():
    top = reference_markdown(aci.config).split("### `top level`")[1].split("\n### ")[0]
    assert "| `agent_defaults` | `dict` |" in top and "(#agents-n)" in top


def test_log_every_says_the_step_is_simulated_time():
    """The global step is simulated milliseconds (microseconds off the millisecond grid), not
    the record index (issue 30)."""
    from aci.logger import step_unit

    assert step_unit(0.01) == 1e-3 and step_unit(2.5e-4) == 1e-6
    doc = " ".join(field_docstrings(aci.config.LogConfig)["every"].split())
    assert "milliseconds" in doc and "microseconds" in doc and "record index" not in doc


def test_a_field_without_docstring_is_found(monkeypatch):
    # The check above can fail: a dataclass with an undocumented field is reported.
    @dataclasses.dataclass
    class Probe:
        documented: int = 1
        """A docstring."""
        bare: int = 2

    assert field_docstrings(Probe) == {"documented": "A docstring."}


def test_readme_is_short_and_links_into_the_docs():
    readme = (ROOT / "README.md").read_text()
    assert len(readme) <= 12_000, len(readme)
    links = re.findall(r"\]\((docs/[^)#]+)", readme)
    assert links, "the README links into the docs"
    for link in links:
        assert (ROOT / link).is_file(), link


def nav_pages(nav):
    for entry in nav:
        value = next(iter(entry.values())) if isinstance(entry, dict) else entry
        if isinstance(value, list):
            yield from nav_pages(value)
        else:
            yield value


def test_every_page_is_in_the_nav():
    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    in_nav = set(nav_pages(config["nav"]))
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    assert pages == in_nav, f"not in the nav: {pages - in_nav}; missing: {in_nav - pages}"


def anchors(page):
    text = page.read_text()
    explicit = set(re.findall(r"\{#([\w-]+)\}", text))
    return explicit


def test_code_and_configs_cite_the_method_page_not_spec():
    method_anchors = anchors(DOCS / "method.md")
    cited = set()
    for path in [*ROOT.glob("aci/*.py"), *ROOT.glob("configs/*.yaml"),
                 *ROOT.glob("experiments/*.py"), *ROOT.glob("benchmarks/*.py")]:
        text = path.read_text()
        assert not re.search(r"SPEC (section|\d)", text), path
        cited |= set(re.findall(r"docs/method\.md#([\w-]+)", text))
        for extra in re.findall(r"docs/method\.md#[\w-]+((?:,? (?:to |and )?#[\w-]+)+)", text):
            cited |= set(re.findall(r"#([\w-]+)", extra))
        for page in re.findall(r"(docs/[\w/.-]+\.md)", text):
            assert (ROOT / page).is_file(), (path, page)
    assert cited, "the code cites docs/method.md"
    assert cited <= method_anchors, cited - method_anchors


def test_the_guides_python_example_runs(tmp_path, monkeypatch):
    guide = (DOCS / "guide.md").read_text()
    code = re.search(r"## The Python API\n\n```python\n(.*?)```", guide, re.S).group(1)
    code = code.replace('"configs/', f'"{ROOT}/configs/')
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, "guide.md", "exec"), namespace)  # noqa: S102 - the documented example
    assert namespace["summary"]["status"] == "complete"
    assert (tmp_path / "runs" / "api_demo" / "trajectory.npz").is_file()


@pytest.mark.parametrize("page", sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")))
def test_relative_links_resolve(page):
    # mkdocs --strict checks these too; this runs without MkDocs installed.
    path = DOCS / page
    for target in re.findall(r"\]\(([^)#:\s]+\.(?:md|png))(?:#[\w-]+)?\)", path.read_text()):
        assert (path.parent / target).resolve().is_file(), (page, target)
