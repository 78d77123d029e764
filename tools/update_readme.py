"""Regenerate the configuration reference in docs/configuration.md between its markers (run after changing a
config model)."""

import re
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from tools.config_reference import table  # noqa: E402

readme = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"
text = readme.read_text()
# the built-in keys only: the committed reference must not depend on which packages are installed here
block = "<!-- CONFIG-REFERENCE -->\n" + table(installed=False) + "\n<!-- /CONFIG-REFERENCE -->"
text = re.sub(r"<!-- CONFIG-REFERENCE -->.*?(<!-- /CONFIG-REFERENCE -->|$)", lambda m: block, text, count=1,
              flags=re.S) if "<!-- /CONFIG-REFERENCE -->" in text else text.replace("<!-- CONFIG-REFERENCE -->", block)
readme.write_text(text)
