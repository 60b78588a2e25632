"""Start N ``silica serve`` replicas and a real nginx in front of them, on loopback, without Docker.

This is the docker-compose topology (``docker-compose.yml``) run as plain processes: nginx is
started from the SAME template, ``deploy/nginx/nginx.conf.template``, with its ``${SILICA_NGINX_*}``
placeholders filled in (upstream = the replicas' loopback ports). The reliability tests and the
bench scripts use it (``from silica_harness.cluster import Cluster``), and an operator can run it by hand::

    python scripts/cluster.py --replicas 2 --port 8080          # Ctrl-C stops everything

Every process is started in its own session and stopped (SIGTERM, then SIGKILL) when the
:class:`Cluster` closes, whatever happened.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[2]  # the checkout: harness/silica_harness/cluster.py -> repo root
TEMPLATE = REPO / "deploy" / "nginx" / "nginx.conf.template"
NGINX_BIN = os.environ.get("SILICA_NGINX_BIN", "/usr/sbin/nginx")
_PLACEHOLDER = re.compile(r"\$\{(SILICA_NGINX_[A-Z_]+)\}")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def render_nginx_conf(values: dict[str, str], template: Path = TEMPLATE) -> str:
    """Fill ``${SILICA_NGINX_*}`` placeholders (what the nginx image's envsubst does); any one left
    unfilled is an error, nginx's own ``$variables`` are untouched."""
    text = template.read_text()
    missing = sorted({m for m in _PLACEHOLDER.findall(text) if m not in values})
    if missing:
        raise KeyError(f"nginx template placeholders without a value: {', '.join(missing)}")
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], text)


def http_get(url: str, timeout: float = 2.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def _silica_command() -> list[str]:
    exe = Path(sys.executable).with_name("silica")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("silica")
    return [found] if found else [sys.executable, "-c", "import sys; from silica_core.cli import main; sys.exit(main())"]


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 20.0) -> Optional[int]:
    """Signal one process we started (by pid), wait, SIGKILL if it outlives ``timeout``."""
    if proc.poll() is not None:
        return proc.returncode
    try:
        proc.send_signal(sig)
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)
    except ProcessLookupError:
        return proc.poll()


@dataclass
class Replica:
    name: str
    port: int
    log_path: Path
    proc: Optional[subprocess.Popen] = None
    exit_code: Optional[int] = None
    stopped_at: Optional[float] = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def addr(self) -> str:
        return f"127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


@dataclass
class Cluster:
    """``with Cluster(replicas=2) as c: httpx.get(c.url + "/v1/info")``."""

    replicas: int = 2
    port: int = 0  # nginx listen port on 127.0.0.1; 0 = a free one
    workdir: Optional[Path] = None
    model: Optional[str] = None  # SILICA_MODEL; None = the embedded default weights at `processing_resolution`
    processing_resolution: int = 64  # SILICA_PROCESSING_RESOLUTION of the default weights (unused with `model`)
    env: dict = field(default_factory=dict)  # extra SILICA_* settings for every replica
    max_body: str = "32m"
    read_timeout: str = "310s"
    ready_timeout: float = 120.0
    with_nginx: bool = True  # False: replicas only (lifecycle tests)
    nodes: list[Replica] = field(default_factory=list)
    nginx: Optional[subprocess.Popen] = None

    def __post_init__(self):
        self._own_workdir = self.workdir is None
        self.workdir = Path(self.workdir or tempfile.mkdtemp(prefix="silica-cluster-"))
        os.chmod(self.workdir, 0o755)  # nginx workers run as an unprivileged user when we are root
        self.port = self.port or free_port()

    # ------------------------------------------------------------------ paths and urls
    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1/stream"

    @property
    def nginx_prefix(self) -> Path:
        return self.workdir / "nginx"

    @property
    def access_log(self) -> Path:
        return self.nginx_prefix / "access.log"

    @property
    def nginx_log(self) -> Path:
        return self.nginx_prefix / "nginx.stderr.log"

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> "Cluster":
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def replica_env(self) -> dict:
        env = dict(os.environ)
        env.update({
            "SILICA_HOST": "127.0.0.1",
            "SILICA_LOG_LEVEL": "warning",
            "SILICA_ACCESS_LOG": "false",
            "SILICA_CPU_WORKERS": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        })
        if self.model is None:  # the embedded default model, processing at `processing_resolution`
            env.pop("SILICA_MODEL", None)
            env["SILICA_PROCESSING_RESOLUTION"] = str(int(self.processing_resolution))
        else:
            env["SILICA_MODEL"] = self.model
        env.update({k: str(v) for k, v in self.env.items()})
        return env

    def start(self) -> None:
        env = self.replica_env()
        for i in range(self.replicas):
            node = Replica(f"r{i}", free_port(), self.workdir / f"replica-r{i}.log")
            self.nodes.append(node)
            self._spawn(node, env)
        for node in self.nodes:
            self.wait_ready(node)
        if self.with_nginx:
            self.start_nginx()

    def _spawn(self, node: Replica, env: dict) -> None:
        env = dict(env, SILICA_PORT=str(node.port))
        with open(node.log_path, "ab") as log:
            node.proc = subprocess.Popen(_silica_command() + ["serve", "--host", "127.0.0.1", "--port", str(node.port)],
                                         env=env, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         cwd=self.workdir, start_new_session=True)
        node.exit_code = node.stopped_at = None

    def restart(self, node: Replica) -> None:
        """Start a stopped replica again on its port (nginx picks it up after fail_timeout)."""
        if node.alive():
            raise RuntimeError(f"{node.name} is still running")
        self._spawn(node, self.replica_env())
        self.wait_ready(node)

    def wait_ready(self, node: Replica) -> None:
        end = time.monotonic() + self.ready_timeout
        while time.monotonic() < end:
            if node.proc.poll() is not None:
                raise RuntimeError(f"replica {node.name} exited with {node.proc.returncode} before it was ready:\n"
                                   f"{node.log()[-3000:]}")
            try:
                if http_get(node.url + "/readyz", timeout=1.0)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"replica {node.name} not ready after {self.ready_timeout} s:\n{node.log()[-3000:]}")

    def nginx_values(self) -> dict[str, str]:
        servers = "\n        ".join(f"server {n.addr} max_fails=1 fail_timeout=2s;" for n in self.nodes)
        return {
            "SILICA_NGINX_WORKERS": "1",
            "SILICA_NGINX_LISTEN": f"127.0.0.1:{self.port}",
            "SILICA_NGINX_UPSTREAM_SERVERS": servers,
            "SILICA_NGINX_MAX_BODY": self.max_body,
            "SILICA_NGINX_READ_TIMEOUT": self.read_timeout,
            "SILICA_NGINX_ACCESS_LOG": str(self.access_log),
        }

    def start_nginx(self) -> None:
        if not Path(NGINX_BIN).exists():
            raise FileNotFoundError(f"{NGINX_BIN} not found: run `bash scripts/install-system-deps.sh`")
        self.nginx_prefix.mkdir(parents=True, exist_ok=True)
        os.chmod(self.nginx_prefix, 0o755)
        conf = self.nginx_prefix / "nginx.conf"
        conf.write_text(render_nginx_conf(self.nginx_values()))
        check = subprocess.run([NGINX_BIN, "-t", "-q", "-p", str(self.nginx_prefix), "-c", str(conf)],
                               capture_output=True, text=True, timeout=20)
        if check.returncode != 0:
            raise RuntimeError(f"nginx -t rejected {conf}:\n{check.stderr}")
        with open(self.nginx_log, "ab") as log:
            self.nginx = subprocess.Popen([NGINX_BIN, "-p", str(self.nginx_prefix), "-c", str(conf), "-g", "daemon off;"],
                                          stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          start_new_session=True)
        end = time.monotonic() + 15
        while time.monotonic() < end:
            if self.nginx.poll() is not None:
                raise RuntimeError(f"nginx exited with {self.nginx.returncode}:\n{self.nginx_log.read_text()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise TimeoutError("nginx did not listen within 15 s")

    def stop_replica(self, node: Replica, sig: int = signal.SIGTERM, timeout: float = 40.0) -> Optional[int]:
        node.exit_code = _stop(node.proc, sig, timeout)
        node.stopped_at = time.monotonic()
        return node.exit_code

    def close(self) -> None:
        if self.nginx is not None:
            _stop(self.nginx, signal.SIGTERM, 10)
        for node in self.nodes:
            if node.proc is not None:
                _stop(node.proc, signal.SIGTERM, 20)
        if self._own_workdir and not os.environ.get("SILICA_KEEP_CLUSTER_DIR"):
            shutil.rmtree(self.workdir, ignore_errors=True)

    # ------------------------------------------------------------------ what happened
    def access_entries(self) -> list[dict]:
        """nginx access-log lines parsed: request, status, upstream (``host:port`` list), rid."""
        out = []
        if not self.access_log.exists():
            return out
        pat = re.compile(r'"(?P<request>[^"]*)" (?P<status>\d+) \d+ upstream=(?P<upstream>\S+) ustatus=(?P<ustatus>\S+) '
                         r'rt=(?P<rt>\S+) urt=(?P<urt>\S+) rid=(?P<rid>\S+)')
        for line in self.access_log.read_text(errors="replace").splitlines():
            m = pat.search(line)
            if m:
                d = m.groupdict()
                d["status"] = int(d["status"])
                out.append(d)
        return out

    def by_addr(self) -> dict[str, Replica]:
        return {n.addr: n for n in self.nodes}


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--replicas", type=int, default=2)
    ap.add_argument("--port", type=int, default=8080, help="nginx port on 127.0.0.1")
    ap.add_argument("--model", default=None, help="SILICA_MODEL for every replica (default: the embedded model)")
    ap.add_argument("--processing-resolution", type=int, default=256,
                    help="with the default model: its processing_resolution (64 keeps CPU low)")
    args = ap.parse_args(argv)
    cluster = Cluster(args.replicas, args.port, model=args.model, processing_resolution=args.processing_resolution)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    with cluster:
        print(f"nginx on {cluster.url} -> " + ", ".join(f"{n.name}={n.url}" for n in cluster.nodes), flush=True)
        try:
            while not stop["now"] and cluster.nginx.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
    return 0
