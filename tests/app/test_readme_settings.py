"""The settings table in docs/service.md ("Configuration") lists every setting, with the default the code has."""

from __future__ import annotations

import re
from pathlib import Path

from app.settings import Settings

DOC = Path(__file__).resolve().parents[2] / "docs" / "service.md"


def test_every_setting_is_in_the_docs_table_with_its_default():
    text = DOC.read_text()
    start = re.search(r"^#+ Configuration\s*$", text, flags=re.M)
    assert start, "docs/service.md has no Configuration section"
    section = text[start.end():]
    end = re.search(r"^#+ ", section, flags=re.M)
    section = section[:end.start()] if end else section
    rows = dict(re.findall(r"^\| `SILICA_([A-Z0-9_]+)` \| ([^|]+) \|", section, flags=re.M))
    fields = Settings.model_fields
    assert sorted(rows) == sorted(name.upper() for name in fields), "docs/service.md settings table is out of date"
    for name, f in fields.items():
        default = f.default_factory() if f.default_factory else f.default
        shown = rows[name.upper()].strip()
        if default is None or default == []:
            assert shown in ("(unset)", "(empty)", "``"), (name, shown)
            continue
        if isinstance(default, list):
            want = ",".join(default)
        else:
            want = str(default).lower() if isinstance(default, bool) else str(default)
        assert shown.strip("`") == want, (name, shown, want)
