"""The docs stay true: the configuration reference lists every key with its current default, the README every config."""

import re

from conftest import ROOT

from hil_core.config import Config
from tools.config_reference import rows, table


def test_configuration_reference_lists_every_config_key_with_its_default():
    text = (ROOT / "docs" / "configuration.md").read_text()
    for key, default, _, _ in rows(Config, installed=False):  # an installed law's keys are not in the committed docs
        line = f"| `{key}` | `{default.replace('|', chr(92) + '|')}` |"
        assert line in text, f"docs/configuration.md is stale for {key}: run tools/update_readme.py"


def test_readme_mentions_every_config_file():
    text = (ROOT / "README.md").read_text()
    for f in (ROOT / "configs").glob("*.yaml"):
        assert f.name in text, f.name


def test_configuration_reference_is_the_generated_table_itself():
    """Not only every key and default: ranges and meanings too (a changed Field shows up here)."""
    text = (ROOT / "docs" / "configuration.md").read_text()
    assert "<!-- CONFIG-REFERENCE -->\n" + table(installed=False) + "\n<!-- /CONFIG-REFERENCE -->" in text, \
        "docs/configuration.md is stale: run tools/update_readme.py"


def test_readme_stays_a_users_guide_of_at_most_300_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines: move long text to docs/<topic>.md"


def _anchors(md_file):
    """The heading anchors of a Markdown file as GitHub makes them (lower case, punctuation dropped, - for space)."""
    text = re.sub(r"^```.*?^```", "", md_file.read_text(), flags=re.S | re.M)
    return [re.sub(r"[^a-z0-9 _-]", "", h.lstrip("#").strip().lower()).replace(" ", "-")
            for h in text.splitlines() if h.startswith("#")]


def _broken_links(md_file):
    """Relative links of md_file (outside code blocks) whose file, or heading, does not exist."""
    text = re.sub(r"^```.*?^```", "", md_file.read_text(), flags=re.S | re.M)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if "://" in target or target.startswith("mailto:"):
            continue
        path, _, anchor = target.partition("#")
        linked = (md_file.parent / path) if path else md_file
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif anchor and linked.suffix == ".md" and anchor not in _anchors(linked):
            broken.append(f"{target}: no such heading")
    return broken


def test_readme_links_and_paths_exist():
    text = (ROOT / "README.md").read_text()
    assert not _broken_links(ROOT / "README.md"), f"README links to {_broken_links(ROOT / 'README.md')}"
    for path in re.findall(r"`((?:configs|docs|tools|examples|protocol|scripts|bench)/[^`\s]+)`", text):
        assert (ROOT / path).exists(), f"README names {path}: no such file"


def test_docs_links_resolve():
    """Every relative link in docs/ (file and heading) leads somewhere: a renamed doc or section shows up here."""
    docs = sorted((ROOT / "docs").rglob("*.md"))
    assert len(docs) >= 10
    broken = {str(f.relative_to(ROOT)): b for f in docs if (b := _broken_links(f))}
    assert not broken, f"broken links in docs/: {broken}"


def test_broken_link_finder_finds_a_missing_file_and_a_missing_heading(tmp_path):
    (tmp_path / "other.md").write_text("# A heading, with punctuation\n\n```\n# not a heading\n```\n")
    (tmp_path / "doc.md").write_text(
        "[ok](other.md) [ok](other.md#a-heading-with-punctuation) [web](https://example.org/x)\n"
        "[gone](missing.md) [no heading](other.md#not-a-heading) [self](#nowhere)\n"
        "```\n[in a code block](missing_too.md)\n```\n")
    assert _broken_links(tmp_path / "doc.md") == [
        "missing.md: no such file", "other.md#not-a-heading: no such heading", "#nowhere: no such heading"]
