"""docker-compose.yml alone and with every override in deploy/, as a compose implementation reads them.

No Docker engine runs here, so the files are never started; what can be proven without one is:
- podman-compose (a compose implementation we did not write) merges each combination, interpolating
  the variables, and the merged file is valid against the Compose Specification's JSON schema (the copy
  check-jsonschema ships);
- the merged values agree with the service they run: the image's healthcheck path, the drain timeout
  below the stop grace period, nginx's body limit and read timeout against the service's own limits;
- the nginx config the compose stack would run (its template through envsubst exactly as the nginx
  image's entrypoint does, with the compose file's own SILICA_NGINX_* values) passes `nginx -t`, with the
  compose service name `silica` resolving as Docker's DNS would make it.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
BASE = REPO / "docker-compose.yml"
OVERRIDES = sorted((REPO / "deploy").glob("compose.*.yml"))
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"


def merged(*files: Path, env: dict[str, str] | None = None) -> dict:
    """`podman-compose config` of these files (dry run: no podman needed), parsed."""
    args = [sys.executable, "-m", "podman_compose", "--dry-run"]
    for f in files:
        args += ["-f", str(f)]
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("SILICA_", "TORCH_", "COMPOSE_"))}
    r = subprocess.run(args + ["config"], capture_output=True, text=True, cwd=REPO, env={**clean, **(env or {})},
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return yaml.safe_load(r.stdout)


def combinations() -> list[tuple[Path, ...]]:
    return [(BASE,)] + [(BASE, o) for o in OVERRIDES]


def ids(files: tuple[Path, ...]) -> str:
    return "+".join(f.name for f in files)


def test_the_overrides_are_found():
    assert "compose.cpu.yml" in [o.name for o in OVERRIDES]  # every deploy/compose.*.yml is checked below


@pytest.mark.parametrize("files", combinations(), ids=ids)
def test_merged_file_is_valid_compose(files, tmp_path):
    doc = merged(*files)
    out = tmp_path / "merged.yml"
    out.write_text(yaml.safe_dump(doc))
    r = subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert set(doc["services"]) == {"silica", "nginx"}


def test_schema_check_catches_a_misspelt_key(tmp_path):
    """The schema step is not a rubber stamp: a key compose does not know fails it."""
    bad = tmp_path / "bad.yml"
    bad.write_text(BASE.read_text().replace("stop_grace_period:", "stop_grace_periode:"))
    r = subprocess.run([sys.executable, "-m", "check_jsonschema", "--builtin-schema", "vendor.compose-spec", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "stop_grace_periode" in r.stdout


def test_gpu_default_and_cpu_override():
    gpu = merged(BASE)["services"]["silica"]
    assert gpu["image"] == "silica:cu128" and dict(_args(gpu))["TORCH_VARIANT"] == "cu128"
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    # (interpolated values stay strings in the merged file; compose casts them by the schema)
    assert [{**d, "count": int(d["count"])} for d in devices] == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]
    cpu = merged(BASE, REPO / "deploy" / "compose.cpu.yml")["services"]["silica"]
    assert cpu["image"] == "silica:cpu" and dict(_args(cpu))["TORCH_VARIANT"] == "cpu"
    assert not cpu["deploy"]["resources"]["reservations"].get("devices")
    # the rest of the service is the base file's
    assert cpu["healthcheck"] == gpu["healthcheck"] and cpu["volumes"] == gpu["volumes"]


def test_variables_are_interpolated():
    doc = merged(BASE, env={"SILICA_REPLICAS": "3", "SILICA_MODELS_DIR": "/srv/models", "SILICA_HTTP_PORT": "9090"})
    silica, nginx = doc["services"]["silica"], doc["services"]["nginx"]
    assert int(silica["deploy"]["replicas"]) == 3
    assert silica["volumes"] == ["/srv/models:/models:ro"]
    assert nginx["ports"] == ["9090:8080"]


@pytest.mark.parametrize("files", combinations(), ids=ids)
def test_values_agree_with_the_service(files):
    doc = merged(*files)
    silica, nginx = doc["services"]["silica"], doc["services"]["nginx"]
    env = silica["environment"]
    defaults = Settings()
    assert "/readyz" in " ".join(silica["healthcheck"]["test"])
    assert silica["expose"] == ["8000"]
    assert _seconds(silica["stop_grace_period"]) > float(env["SILICA_DRAIN_TIMEOUT_S"])
    assert nginx["depends_on"]["silica"]["condition"] == "service_healthy"
    ng = nginx["environment"]
    assert _bytes(ng["SILICA_NGINX_MAX_BODY"]) == int(env["SILICA_MAX_UPLOAD_BYTES"]) == defaults.max_upload_bytes
    assert _seconds(ng["SILICA_NGINX_READ_TIMEOUT"]) > defaults.max_timeout_ms / 1000
    template = nginx["volumes"][0].split(":")[0]
    assert (REPO / template).is_file(), template


@pytest.mark.nginx
@pytest.mark.parametrize("files", combinations(), ids=ids)
def test_compose_nginx_config_passes_nginx_t(files, tmp_path):
    nginx = merged(*files)["services"]["nginx"]
    env = {k: str(v) for k, v in nginx["environment"].items()}
    template = REPO / nginx["volumes"][0].split(":")[0]
    # the nginx image's 20-envsubst-on-templates.sh: only the variables matching NGINX_ENVSUBST_FILTER
    # that are defined, written to NGINX_ENVSUBST_OUTPUT_DIR / the template's name less .template
    pattern = re.compile(env["NGINX_ENVSUBST_FILTER"])
    defined = " ".join(f"${{{k}}}" for k in sorted(env) if pattern.search(k))
    rendered = subprocess.run(["envsubst", defined], input=template.read_text(), capture_output=True, text=True,
                              env={**os.environ, **env}, check=True).stdout
    directives = "\n".join(line.split("#", 1)[0] for line in rendered.splitlines())
    assert "${SILICA_NGINX_" not in directives, "a placeholder the compose file does not define"
    assert "$connection_upgrade" in rendered  # nginx's own variables are left alone
    conf = tmp_path / Path(template.name).stem
    conf.write_text(rendered)
    # Docker's DNS answers the service name; here a private mount namespace's /etc/hosts does
    hosts = tmp_path / "hosts"
    hosts.write_text("127.0.0.1 localhost silica\n")
    r = subprocess.run(["unshare", "--mount", "sh", "-c", 'mount --bind "$1" /etc/hosts && exec "$2" -t -q -p "$3" -c "$4"',
                        "sh", str(hosts), NGINX, str(tmp_path), str(conf)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # and the same file without that name is refused: nginx -t did resolve the upstream
    r = subprocess.run([NGINX, "-t", "-q", "-p", str(tmp_path), "-c", str(conf)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and 'host not found in upstream "silica:8000"' in r.stderr


def _args(service: dict) -> list[tuple[str, str]]:
    args = service["build"]["args"]
    if isinstance(args, dict):
        return [(k, str(v)) for k, v in args.items()]
    return [tuple(a.split("=", 1)) for a in args]


def _seconds(v: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", str(v))
    assert m, v
    return float(m[1]) * {"ms": 0.001, "s": 1, "m": 60, None: 1}[m[2]]


def _bytes(v: str) -> int:
    m = re.fullmatch(r"(\d+)([kKmMgG])?", str(v))
    assert m, v
    return int(m[1]) * {"k": 1024, "m": 1024**2, "g": 1024**3, None: 1}[m[2] and m[2].lower()]
