"""docs/architecture.md's rules hold: every import statement of the tree (inside functions too) goes only
where its room's row allows, no room imports a package its row forbids, every module has a row and every row
a module, and the picture was drawn from the table as it is."""

from __future__ import annotations

import ast
import hashlib
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "architecture.md"
PICTURE = REPO / "docs" / "architecture.svg"
#: import name -> its folder
PACKAGES = {"silica_protocol": REPO / "protocol" / "silica_protocol", "silica_client": REPO / "clients" / "silica_client",
            "silica_core": REPO / "silica_core", "app": REPO / "app", "silica_harness": REPO / "harness" / "silica_harness"}


def rules_text() -> str:
    text = DOC.read_text()
    return text[text.index("<!-- rules: begin"):text.index("<!-- rules: end -->")]


def rules() -> dict[str, dict]:
    """room -> {"may": [names, X.* for X and the rooms under it], "never": [top-level packages]}."""
    out = {}
    for line in rules_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4 or not cells[0].startswith("`"):
            continue
        room = cells[0].strip("`")
        may = [] if cells[2] in ("-", "") else [c.strip().strip("`") for c in cells[2].split(",")]
        never = [c.strip() for c in cells[3].split(",") if c.strip()]
        out[room] = {"may": may, "never": never}
    return out


def modules() -> dict[str, Path]:
    """Every module of the tree's packages by its dotted name (``pkg/__init__.py`` is ``pkg``)."""
    out = {}
    for name, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [name, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = modules()
RULES = rules()


def room_of(module: str) -> str | None:
    found = [r for r in RULES if module == r or module.startswith(r + ".")]
    return max(found, key=len) if found else None


def imports(module: str, path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in ``path``; ``from pkg import name`` is ``pkg.name`` where that is a
    module, else ``pkg``; relative imports made absolute."""
    is_pkg = path.name == "__init__.py"
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
            for a in node.names:
                target = f"{base}.{a.name}"
                out.append((node.lineno, target if target in MODULES else base))
    return out


def allowed(room: str, target_room: str) -> bool:
    if target_room == room:
        return True
    for name in RULES[room]["may"]:
        if name.endswith(".*"):
            top = name[:-2]
            if target_room == top or target_room.startswith(top + "."):
                return True
        elif target_room == name:
            return True
    return False


def test_the_table_is_read_and_names_real_rooms():
    assert len(RULES) >= 25 and "silica_protocol.wire" in RULES and "app.service" in RULES
    for room, rule in RULES.items():
        assert any(m == room or m.startswith(room + ".") for m in MODULES), f"no module is in room {room}"
        for name in rule["may"]:
            assert name.removesuffix(".*") in RULES, f"{room} may import {name}, which is no room of the table"


def test_every_module_has_a_room():
    missing = sorted(m for m in MODULES if room_of(m) is None)
    assert not missing, f"modules without a row in docs/architecture.md: {missing}"


def test_every_import_goes_where_its_rooms_row_allows():
    wrong = []
    for module, path in sorted(MODULES.items()):
        room = room_of(module)
        for line, target in imports(module, path):
            top = target.split(".")[0]
            where = f"{path.relative_to(REPO)}:{line}"
            if top in PACKAGES:
                target_room = room_of(target)
                if target_room is None or not allowed(room, target_room):
                    wrong.append(f"{where}: {room} imports {target} ({target_room})")
            elif top in RULES[room]["never"]:
                wrong.append(f"{where}: {room} imports {target}, which its row forbids")
    assert not wrong, "imports docs/architecture.md does not allow:\n" + "\n".join(wrong)


@pytest.mark.parametrize("case", ["a room", "a forbidden package", "a relative import"])
def test_the_check_would_see_a_wrong_import(case, tmp_path):
    """The checker itself: a protocol module importing the SDK, the model importing fastapi, and a relative
    import out of the frame path into the HTTP edge are each caught."""
    module, source = {
        "a room": ("silica_protocol.wire.x", "from silica_client.sdk import SilicaClient\n"),
        "a forbidden package": ("silica_core.model.x", "def f():\n    import fastapi\n"),
        "a relative import": ("app.x", "from .http.negotiation import choose_kind\n"),
    }[case]
    path = tmp_path / "x.py"
    path.write_text(source)
    room = room_of(module) if case != "a relative import" else "app.service"
    bad = []
    for _, target in imports(module, path):
        top = target.split(".")[0]
        if top in PACKAGES:
            bad.append(not allowed(room, room_of(target)))
        else:
            bad.append(top in RULES[room]["never"])
    assert any(bad), (case, imports(module, path))


def test_the_picture_was_drawn_from_this_table():
    digest = hashlib.sha256(rules_text().encode()).hexdigest()[:16]
    found = re.search(r"rules-sha256: ([0-9a-f]{16})", PICTURE.read_text())
    assert found and found.group(1) == digest, \
        "docs/architecture.svg is older than the rules table: python scripts/architecture_picture.py"
