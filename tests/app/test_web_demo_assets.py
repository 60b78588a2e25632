"""The web demo's own files, without a browser: the vendored JavaScript is the pinned npm release's (digests
in app/static/vendor/README.md), the example frames are the shared sample data's, byte for byte, under a
licence that lets them ship (app/static/examples/README.md), every file is served by the service with its
type and packaged into the wheel, and the page asks for nothing that is not."""

from __future__ import annotations

import fnmatch
import hashlib
import json
import re
import tomllib

import pytest
from fastapi.testclient import TestClient
from service_helpers import make_settings

from app.main import create_app
from app.routes.web import STATIC_DIR

REPO = STATIC_DIR.parents[1]


def _digests(readme) -> dict[str, str]:
    """``| `path` | `sha256` |`` rows of a README's table."""
    return dict(re.findall(r"^\| `([^`]+)` \| `([0-9a-f]{64})` \|", readme.read_text(), flags=re.M))


def _sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_vendored_javascript_is_the_pinned_release_with_its_licence():
    vendor = STATIC_DIR / "vendor"
    digests = _digests(vendor / "README.md")
    files = sorted(str(p.relative_to(vendor)) for p in vendor.rglob("*") if p.is_file() and p.name != "README.md")
    assert files == sorted(digests), "every vendored file is listed with its digest, and only those"
    for rel, digest in digests.items():
        assert _sha256(vendor / rel) == digest, rel
    assert 'const t="185"' in (vendor / "three-0.185.1" / "three.core.min.js").read_text()[:200]  # its REVISION
    assert "js-yaml 4.1.0" in (vendor / "js-yaml-4.1.0" / "js-yaml.mjs").read_text()[:200]
    for lic in ("three-0.185.1/LICENSE", "js-yaml-4.1.0/LICENSE"):
        assert "MIT License" in (vendor / lic).read_text()[:40]
    # the import map names the same pinned files
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', (STATIC_DIR / "index.html").read_text(),
                                   re.S).group(1))["imports"]
    assert imports == {"three": "/static/vendor/three-0.185.1/three.module.min.js",
                       "three/addons/": "/static/vendor/three-0.185.1/",
                       "js-yaml": "/static/vendor/js-yaml-4.1.0/js-yaml.mjs"}


def test_example_frames_are_the_shared_data_under_their_licences(shared_data, manifest):
    ex_dir = STATIC_DIR / "examples"
    digests = _digests(ex_dir / "README.md")
    for name, digest in digests.items():
        assert _sha256(ex_dir / name) == digest, name
    examples = json.loads((ex_dir / "examples.json").read_text())["examples"]
    shipped = {e["image"] for e in examples} | {e["depth"] for e in examples}
    assert shipped == set(digests)
    # the same bytes as the shared sample data, with its units and intrinsics
    by_name = {p.name: p for p in shared_data.rglob("*") if p.is_file()}
    for name in shipped:
        assert _sha256(by_name[name]) == digests[name], name
    cg, tum = manifest["glass_gt"], manifest["rgbd"]["tum"]
    i = cg["intrinsics"]
    for e in examples:
        if e["id"].startswith("cleargrasp"):
            frame = cg["frames"][e["id"].split("_")[1]]
            assert (e["image"], e["depth"]) == tuple(p.split("/")[1] for p in (frame["rgb"], frame["depth_sensor"]))
            assert e["depth_scale"] == frame["depth_scale"]
            assert e["intrinsics"] == ",".join(f"{i[k]:g}" for k in ("fx", "fy", "cx", "cy"))
            assert "Apache-2.0" in e["credit"] and "Apache-2.0" in cg["source"]
        else:
            assert (e["image"], e["depth"]) == (tum["rgb"].split("/")[1], tum["depth"].split("/")[1])
            assert e["depth_scale"] == tum["depth_scale"]
            d = tum["intrinsics_default"]
            assert e["intrinsics"] == ",".join(f"{d[k]:g}" for k in ("fx", "fy", "cx", "cy"))
            assert "CC BY 4.0" in e["credit"] and "CC BY 4.0" in tum["source"]
    assert "Apache License" in (ex_dir / "LICENSE-Apache-2.0.txt").read_text()[:200]


def test_every_static_file_is_packaged_and_served_with_its_type(small_pipeline):
    patterns = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["app"]
    files = [p.relative_to(STATIC_DIR.parent).as_posix() for p in STATIC_DIR.rglob("*") if p.is_file()]
    unpackaged = [f for f in files if not any(fnmatch.fnmatchcase(f, pat) and f.count("/") == pat.count("/")
                                              for pat in patterns)]
    assert not unpackaged, f"static files the wheel would leave out: {unpackaged}"
    types = {".js": "javascript", ".mjs": "javascript", ".css": "text/css", ".html": "text/html",
             ".png": "image/png", ".jpg": "image/jpeg", ".json": "application/json"}
    with TestClient(create_app(make_settings(), pipeline=small_pipeline)) as c:
        for f in files:
            ext = "." + f.rsplit(".", 1)[-1]
            if ext not in types:
                continue
            r = c.get("/" + f)
            assert r.status_code == 200, f
            assert types[ext] in r.headers["content-type"], (f, r.headers["content-type"])


@pytest.mark.parametrize("page", ["index.html"])
def test_the_page_asks_only_for_local_files(page):
    """Every URL in the page, its modules' imports and fetches is on this service (the browser tests also
    refuse any request off this host while the page runs)."""
    text = (STATIC_DIR / page).read_text()
    urls = re.findall(r'(?:src|href)="([^"]+)"', text) + re.findall(r'"(/static/[^"]+)"', text)
    for js in STATIC_DIR.glob("*.js"):
        src = js.read_text()
        assert "http://" not in src and "https://" not in src, js.name
        urls += re.findall(r'from "([^"]+)"', src) + re.findall(r'import\("([^"]+)"\)', src)
    for u in urls:
        if u.startswith(("data:", "#")) or u in ("three", "three/addons/OrbitControls.js", "js-yaml"):
            continue
        assert u.startswith(("/", "./")) and not u.startswith("//"), u
        if u.startswith("./"):
            assert (STATIC_DIR / u[2:]).is_file(), u
        elif u.startswith("/static/") and not u.endswith("/"):
            assert (STATIC_DIR / u[len("/static/"):]).is_file(), u
