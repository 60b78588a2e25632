"""The README's configuration table lists every setting, with the default the code has."""

from __future__ import annotations

import re
from pathlib import Path

from app.settings import Settings

README = Path(__file__).resolve().parents[2] / "README.md"


def test_every_setting_is_in_the_readme_table_with_its_default():
    text = README.read_text()
    section = text[text.index("### Configuration"):]
    section = section[:section.index("\n### ", 5)]
    rows = dict(re.findall(r"^\| `SILICA_([A-Z0-9_]+)` \| ([^|]+) \|", section, flags=re.M))
    fields = Settings.model_fields
    assert sorted(rows) == sorted(name.upper() for name in fields), "README settings table is out of date"
    for name, f in fields.items():
        default = f.default_factory() if f.default_factory else f.default
        shown = rows[name.upper()].strip()
        if default is None or default == []:
            assert shown in ("(unset)", "(empty)", "``"), (name, shown)
            continue
        want = ",".join(default) if isinstance(default, list) else str(default).lower() if isinstance(default, bool) else str(default)
        assert shown.strip("`") == want, (name, shown, want)
