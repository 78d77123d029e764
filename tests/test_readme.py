"""The docs stay true: the configuration reference lists every key with its current default, the README every config."""

import re

from conftest import ROOT

from hil_core.config import Config
from tools.config_reference import rows, table


def test_configuration_reference_lists_every_config_key_with_its_default():
    text = (ROOT / "docs" / "configuration.md").read_text()
    for key, default, _, _ in rows(Config):
        line = f"| `{key}` | `{default.replace('|', chr(92) + '|')}` |"
        assert line in text, f"docs/configuration.md is stale for {key}: run tools/update_readme.py"


def test_readme_mentions_every_config_file():
    text = (ROOT / "README.md").read_text()
    for f in (ROOT / "configs").glob("*.yaml"):
        assert f.name in text, f.name


def test_configuration_reference_is_the_generated_table_itself():
    """Not only every key and default: ranges and meanings too (a changed Field shows up here)."""
    text = (ROOT / "docs" / "configuration.md").read_text()
    assert "<!-- CONFIG-REFERENCE -->\n" + table() + "\n<!-- /CONFIG-REFERENCE -->" in text, \
        "docs/configuration.md is stale: run tools/update_readme.py"


def test_readme_stays_a_users_guide_of_at_most_300_lines():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines: move long text to docs/<topic>.md"


def test_readme_links_and_paths_exist():
    text = (ROOT / "README.md").read_text()
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if "://" in target:
            continue
        path, _, anchor = target.partition("#")
        assert (ROOT / path).exists(), f"README links to {target}: no such file"
        if anchor:
            headings = [re.sub(r"[^a-z0-9 _-]", "", h.lstrip("#").strip().lower()).replace(" ", "-")
                        for h in (ROOT / path).read_text().splitlines() if h.startswith("#")]
            assert anchor in headings, f"README links to {target}: no such heading"
    for path in re.findall(r"`((?:configs|docs|tools|examples|protocol|scripts|bench)/[^`\s]+)`", text):
        assert (ROOT / path).exists(), f"README names {path}: no such file"
