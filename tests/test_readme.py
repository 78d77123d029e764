"""The docs stay true: the configuration reference lists every key with its current default, the README every config."""

from conftest import ROOT

from hil_core.config import Config
from tools.config_reference import rows


def test_configuration_reference_lists_every_config_key_with_its_default():
    text = (ROOT / "docs" / "configuration.md").read_text()
    for key, default, _, _ in rows(Config):
        line = f"| `{key}` | `{default.replace('|', chr(92) + '|')}` |"
        assert line in text, f"docs/configuration.md is stale for {key}: run tools/update_readme.py"


def test_readme_mentions_every_config_file():
    text = (ROOT / "README.md").read_text()
    for f in (ROOT / "configs").glob("*.yaml"):
        assert f.name in text, f.name
