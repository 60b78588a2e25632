"""README.md's "A first request" is what a newcomer gets: its RGB-D curl command, sent as written to the
real app with the embedded default model, answers what the README says to expect."""

from __future__ import annotations

import re
import shlex
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"


def section() -> str:
    text = README.read_text()
    start = text.index("## A first request")
    return text[start:text.index("\n## ", start + 1)]


def rgbd_curl() -> dict[str, str]:
    """The -F fields of the README's multipart curl command (the one that sends depth)."""
    blocks = re.findall(r"```bash\n(.*?)```", section(), re.S)
    (cmd,) = [b for b in blocks if "-F depth=" in b]
    argv = shlex.split(cmd.replace("\\\n", " "))
    fields = [argv[i + 1] for i, a in enumerate(argv) if a == "-F"]
    return dict(f.split("=", 1) for f in fields)


def expected() -> dict[str, float]:
    s = " ".join(section().split())
    return {
        "glass_fraction": float(re.search(r"`glass_fraction` about ([0-9.]+)", s)[1]),
        "kept": float(re.search(r"`kept` about (\d+)", s)[1]),
        "replaced": float(re.search(r"`replaced` (\d+)", s)[1]),
        "invalidated": float(re.search(r"`invalidated` about (\d+)", s)[1]),
    }


@pytest.fixture(scope="module")
def client(pipeline):
    settings = Settings(warmup=False, access_log=False, log_level="warning")
    with TestClient(create_app(settings, pipeline=pipeline)) as c:
        end = time.monotonic() + 60
        while c.get("/readyz").status_code != 200:
            assert time.monotonic() < end, "not ready"
            time.sleep(0.05)
        yield c


def test_the_readmes_rgbd_request_answers_what_it_says(client, shared_data):
    fields = rgbd_curl()
    files, data = {}, {}
    for name, value in fields.items():
        if value.startswith("@"):
            assert value.startswith("@../shared/data/"), value  # run from the checkout, the data beside it
            path = shared_data / value.removeprefix("@../shared/data/")
            files[name] = (path.name, path.read_bytes())
        else:
            data[name] = value
    assert set(files) == {"image", "depth"} and "intrinsics" in data
    r = client.post("/v1/predict", files=files, data=data)
    assert r.status_code == 200, r.text
    doc, want = r.json(), expected()
    assert set(doc["outputs"]) == {"mask", "fused_depth"}
    assert doc["glass_fraction"] == pytest.approx(want["glass_fraction"], abs=0.02)
    assert doc["alignment"]["ok"] is False and "non-positive scale" in doc["alignment"]["reason"]
    fusion = doc["fusion"]
    assert fusion["replaced"] == want["replaced"] == 0
    assert fusion["kept"] == pytest.approx(want["kept"], rel=0.01)
    assert fusion["invalidated"] == pytest.approx(want["invalidated"], rel=0.01)


def test_the_other_frame_finds_no_glass_as_it_says(client, shared_data):
    assert "On `cleargrasp_080` the toy finds no glass at all (`glass_fraction` 0)" in " ".join(section().split())
    image = (shared_data / "glass_gt" / "cleargrasp_080_rgb.jpg").read_bytes()
    r = client.post("/v1/predict", content=image, headers={"Content-Type": "image/jpeg"})
    assert r.status_code == 200 and r.json()["glass_fraction"] == 0
