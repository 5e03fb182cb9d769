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


def tutorial_cells():
    """The code cells of examples/first_network.py (jupytext's percent format)."""
    script = (ROOT / "examples" / "first_network.py").read_text()
    cells = [c.strip("\n") for c in script.split("# %%")[1:]]
    return [c.replace("  # noqa: E402", "") for c in cells if not c.startswith(" [markdown]")]


def test_the_tutorial_page_shows_the_scripts_code():
    page = (DOCS / "tutorial.md").read_text()
    assert re.findall(r"```python\n(.*?)\n```", page, re.S) == tutorial_cells()


def test_the_tutorial_runs_from_an_empty_directory(tmp_path, monkeypatch):
    """Six pendulums written as a class in the script itself: learnt and gauged, needing no other
    file (briefly: 0.02 s of simulated time and a coarse gauge)."""
    import math
    import runpy

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ACI_TUTORIAL_DURATION", "0.02")
    monkeypatch.setenv("ACI_TUTORIAL_OUT", str(tmp_path / "first_network"))
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(ROOT / "tests"))])
    namespace = runpy.run_path(str(ROOT / "examples" / "first_network.py"), run_name="__main__")
    result, gauged = namespace["result"], namespace["gauged"]
    assert result.status == "complete" and result.config.n_agents == 6
    assert result.config.dynamics.kind == "__main__:Pendulum"
    assert (tmp_path / "first_network" / "gauge.json").is_file()
    assert [a["agent"] for a in gauged["scenarios"][0]["agents"]] == [1, 2, 3, 4, 5, 6]
    assert math.isfinite(gauged["scenarios"][0]["eps_nash"])


# ---------------------------------------------------------------------------- the link check
PAGES = sorted([*DOCS.rglob("*.md"), ROOT / "README.md", *ROOT.glob("configs/**/*.yaml"),
                *ROOT.glob("examples/*.py")])
REPO_PATH = re.compile(r"(?<![\w./-])((?:aci|tests|configs|benchmarks|experiments|examples|docs)"
                       r"/[\w./-]*\w\.(?:py|md|yaml|png|txt))(#[\w.-]+)?")
"""A path into the repository written in a page's text or code (``tests/test_docs.py``)."""


def slug(heading: str) -> str:
    """The id Python-Markdown's toc gives a heading without an explicit one."""
    import unicodedata

    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).replace("`", "")
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode()
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def page_anchors(page) -> set[str]:
    """Every heading's id (explicit ``{#id}`` or the toc's slug) and every mkdocstrings object."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    out = set()
    for heading in re.findall(r"^#{1,6} (.+)$", text, re.M):
        explicit = re.search(r"\{#([\w-]+)\}\s*$", heading)
        out.add(explicit.group(1) if explicit else slug(heading))
    out |= set(re.findall(r"^::: ([\w.]+)$", text, re.M))
    return out


def headings(page) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {re.sub(r"\s*\{#[\w-]+\}\s*$", "", h).strip()
            for h in re.findall(r"^#{1,6} (.+)$", text, re.M)}


def dangling_references(page) -> list[str]:
    """The links and repository paths of ``page`` that name no file, anchor or section."""
    text = page.read_text()
    bad = []
    for target, anchor in re.findall(r"\]\(([^)#:\s]*)(?:#([\w.-]+))?\)", text):
        path = (page.parent / target).resolve() if target else page
        if not path.is_file():
            bad.append(f"link to a missing file: {target}")
        elif anchor and path.suffix == ".md" and anchor not in page_anchors(path):
            bad.append(f"link to a missing anchor: {target}#{anchor}")
    for target, anchor in REPO_PATH.findall(text):
        if re.search(r"/(?:[A-Z_]+|x)\.\w+$", target):
            continue  # a placeholder: configs/x.yaml, aci/models/NAME.py
        path = ROOT / target
        if not path.is_file():
            bad.append(f"a path the repository does not have: {target}")
        elif anchor and path.suffix == ".md" and anchor[1:] not in page_anchors(path):
            bad.append(f"an anchor {target} does not have: {target}{anchor}")
    for quoted_page, section in re.findall(r"(README|the method page|docs/[\w/.-]+\.md)\W{1,3}\"([^\"]+)\"",
                                           text):
        target = {"README": ROOT / "README.md", "the method page": DOCS / "method.md"}.get(
            quoted_page, ROOT / quoted_page)
        if not target.is_file() or section not in headings(target):
            bad.append(f"a section {target.name} does not have: {section!r}")
    # outside the repository: the specification lives elsewhere, issues in the tracker
    bad += [f"a reference outside the repository: {m!r}"
            for m in re.findall(r"\bSPEC(?: sections?)? ?[\d.]+\b|\bSPEC's\b|\bissue \d+\b", text)]
    return bad


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_dangling_references(page):
    bad = dangling_references(page)
    assert not bad, f"{page.relative_to(ROOT)}: " + "; ".join(bad)


def test_the_link_check_finds_dangling_references(tmp_path):
    (tmp_path / "docs").mkdir()
    page = tmp_path / "docs" / "page.md"
    page.write_text("# Title {#top}\n\n## A section\n\n[ok](#top) [ok](#a-section) [bad](#nowhere) "
                    "[bad](missing.md) see tests/sweep/test_sweep.py and docs/method.md#models, "
                    "README, \"Writing your own basis\", docs/method.md, \"Models\", SPEC 9.4, "
                    "SPEC sections 1-4, issue 16\n")
    bad = dangling_references(page)
    assert bad == ["link to a missing anchor: #nowhere", "link to a missing file: missing.md",
                   "a path the repository does not have: tests/sweep/test_sweep.py",
                   "an anchor docs/method.md does not have: docs/method.md#models",
                   "a section README.md does not have: 'Writing your own basis'",
                   "a section method.md does not have: 'Models'",
                   "a reference outside the repository: 'SPEC 9.4'",
                   "a reference outside the repository: 'SPEC sections 1'",
                   "a reference outside the repository: 'issue 16'"]


def test_the_committed_config_reference_is_the_codes():
    """docs/config.md holds the generated tables (so the repository's web view shows the keys);
    after a change to aci/config.py: python docs/gen_config_reference.py --write."""
    from gen_config_reference import committed_reference

    committed = committed_reference((DOCS / "config.md").read_text())
    assert committed == reference_markdown(aci.config).strip("\n"), (
        "docs/config.md's tables differ from aci/config.py: run python docs/gen_config_reference.py --write")
    assert "| `solver.step_size` | `float` | `0.0005` |" in committed


def test_the_api_reference_lists_the_public_surface_and_every_module():
    import aci as package

    page = (DOCS / "api.md").read_text()
    surface = page.split("<!-- public-surface -->")[1].split("<!-- end of public-surface -->")[0]
    listed = re.findall(r"^- `aci\.(\w+)`", surface, re.M)
    assert sorted(listed) == sorted(package.__all__)
    documented = set(re.findall(r"^::: (aci\.[\w.]+)$", page, re.M))
    modules = {f"aci.{p.stem}" for p in (ROOT / "aci").glob("*.py") if p.stem != "__init__"}
    modules |= {f"aci.{p.parent.name}" for p in (ROOT / "aci").glob("*/__init__.py")}
    assert documented == modules, (f"modules missing from docs/api.md: {sorted(modules - documented)}; "
                                   f"not modules: {sorted(documented - modules)}")
