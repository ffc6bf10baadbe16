"""deploy/nginx/nginx.conf with Debian's nginx: ``nginx -t``, then a real nginx in front of two
loopback stand-ins for the replicas. The test copy of the config differs from the shipped one
only in what the machine gives: the replicas' names (``server-1:8000``, resolved by compose's
DNS) become the stand-ins' loopback ports, the listen ports free ones, the certificate folder
and /tmp a temporary folder with make-dev-certs.sh's certificates."""

from __future__ import annotations

import contextlib
import os
import re
import ssl
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import httpx
import pytest
from deploy_files import NGINX_CONF, compose_services, find_tool, run_tool

from activeface.process import free_port

pytestmark = pytest.mark.integration

MAX_BODY_BYTES = 10 * 1024 * 1024  # ServerSettings.max_body_bytes' default


def _nginx() -> str:
    # Debian installs it in /usr/sbin, which a non-root PATH may lack.
    nginx = find_tool("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if nginx is None:
        pytest.skip("nginx missing: apt-get install -y --no-install-recommends nginx-light")
    return nginx


@dataclass
class Replica:
    """A stand-in for one replica: answers with its name, records the headers it got."""

    name: str
    server: ThreadingHTTPServer | None = None
    headers: list[dict[str, str]] = field(default_factory=list)

    @property
    def port(self) -> int:
        assert self.server
        return self.server.server_address[1]

    def start(self, port: int = 0) -> None:
        replica = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def _answer(self, body: bytes, content_type: str = "text/plain") -> None:
                replica.headers.append(dict(self.headers))
                self.send_response(200)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                # No keep-alive: a stopped stand-in must be gone for nginx, as a dead replica.
                self.send_header("Connection", "close")
                self.end_headers()
                self.wfile.write(body)
                self.close_connection = True

            def do_GET(self) -> None:
                if self.path.startswith("/v1/telemetry/stream"):
                    replica.headers.append(dict(self.headers))
                    # One event now, then a silence longer than the test waits for it.
                    self.send_response(200)
                    self.send_header("Content-Type", "text/event-stream")
                    self.send_header("Connection", "close")
                    self.end_headers()
                    self.wfile.write(f"data: {replica.name}\n\n".encode())
                    self.wfile.flush()
                    time.sleep(3)
                    self.close_connection = True
                    return
                self._answer(replica.name.encode())

            def do_POST(self) -> None:
                length = int(self.headers["Content-Length"])
                received = 0
                while received < length:
                    received += len(self.rfile.read(min(1 << 20, length - received)))
                self._answer(f"{replica.name} {received}".encode())

            def log_message(self, format: str, *args: Any) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.server.daemon_threads = True
        threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True
        ).start()

    def stop(self) -> None:
        assert self.server
        self.server.shutdown()
        self.server.server_close()


def _test_config(tmp: Path, certs: Path, ports: dict[str, int]) -> Path:
    text = NGINX_CONF.read_text()
    for replica, port in ports.items():
        if replica.startswith("server-"):
            text, count = re.subn(rf"\b{replica}:8000\b", f"127.0.0.1:{port}", text)
            assert count == 1, replica  # in the upstream
    text = text.replace("listen 8080;", f"listen 127.0.0.1:{ports['http']};")
    text = text.replace("listen 8443 ssl;", f"listen 127.0.0.1:{ports['https']} ssl;")
    text = text.replace("https://$host:8443", f"https://$host:{ports['https']}")
    text = text.replace("/tmp/", f"{tmp}/").replace("/etc/nginx/tls/", f"{certs}/")
    if os.geteuid() == 0:
        # As root nginx would run its workers as nobody, who cannot enter pytest's folders
        # (0700) to buffer a large body; the container runs all of nginx as one user.
        text = "user root;\n" + text
    if not Path("/etc/nginx/mime.types").exists():
        text = text.replace("include /etc/nginx/mime.types;", "")
    directives = re.sub(r"#.*", "", text).replace(str(tmp), "").replace(str(certs), "")
    assert not re.search(r"server-\d|8443|8080|/etc/nginx/tls|/tmp/", directives)
    config = tmp / "nginx.conf"
    config.write_text(text)
    return config


def test_nginx_config_passes_nginx_t(dev_certs: Path, tmp_path: Path) -> None:
    ports = {"server-1": 1, "server-2": 2, "http": free_port(), "https": free_port()}
    config = _test_config(tmp_path, dev_certs, ports)
    result = run_tool([_nginx(), "-t", "-c", str(config), "-e", "stderr"])
    assert result.returncode == 0, result.stderr
    # nginx -t really checks: a misspelt directive fails it.
    config.write_text(config.read_text().replace("proxy_buffering off;", "proxy_bufering off;"))
    result = run_tool([_nginx(), "-t", "-c", str(config), "-e", "stderr"])
    assert result.returncode != 0 and "proxy_bufering" in result.stderr


@dataclass
class Balancer:
    base: str
    http: str
    replicas: dict[str, Replica]
    tls: ssl.SSLContext

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.base, verify=self.tls, timeout=10.0, **kwargs)


@pytest.fixture()
def balancer(dev_certs: Path, tmp_path: Path) -> Iterator[Balancer]:
    replicas = {name: Replica(name) for name in ("server-1", "server-2")}
    for replica in replicas.values():
        replica.start()
    ports = {name: r.port for name, r in replicas.items()}
    ports |= {"http": free_port(), "https": free_port()}
    config = _test_config(tmp_path, dev_certs, ports)
    process = subprocess.Popen(
        [_nginx(), "-c", str(config), "-e", "stderr", "-g", "daemon off;"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    tls = ssl.create_default_context(cafile=str(dev_certs / "ca.crt"))
    base = f"https://localhost:{ports['https']}"
    try:
        deadline = time.monotonic() + 10
        while True:
            assert process.poll() is None, process.stderr.read() if process.stderr else ""
            try:
                httpx.get(f"{base}/healthz", verify=tls, timeout=1.0)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "nginx did not start"
                time.sleep(0.05)
        yield Balancer(base, f"http://127.0.0.1:{ports['http']}", replicas, tls)
    finally:
        process.terminate()
        process.wait(timeout=10)
        for replica in replicas.values():
            if replica.server is not None:
                with contextlib.suppress(OSError):  # the failover test stopped it already
                    replica.stop()


def test_https_with_the_dev_ca_and_a_redirect_from_http(balancer: Balancer) -> None:
    with balancer.client() as client:
        response = client.get("/v1/identities")
        assert response.status_code == 200
        assert response.headers["strict-transport-security"].startswith("max-age=")
    response = httpx.get(f"{balancer.http}/v1/identities?limit=5", follow_redirects=False)
    assert response.status_code == 301
    https_port = balancer.base.rsplit(":", 1)[1]
    expected = f"https://127.0.0.1:{https_port}/v1/identities?limit=5"
    assert response.headers["location"] == expected
    # A client that does not trust the development CA is refused.
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{balancer.base}/healthz")


def test_both_replicas_serve_and_one_down_is_passed_over(balancer: Balancer) -> None:
    with balancer.client() as client:
        served = {client.get("/v1/identities").text for _ in range(6)}
        assert served == {"server-1", "server-2"}
        last = balancer.replicas["server-1"].headers[-1]
        assert last["X-Forwarded-Proto"] == "https" and last["X-Real-IP"] == "127.0.0.1"
        assert last["Host"].startswith("localhost")
        balancer.replicas["server-2"].stop()
        answers = [client.get("/v1/identities") for _ in range(6)]
        assert [(r.status_code, r.text) for r in answers] == [(200, "server-1")] * 6


def test_telemetry_goes_to_both_replicas(balancer: Balancer) -> None:
    """Edges post and dashboards read telemetry on either replica (they share it), the stream
    included."""
    with balancer.client() as client:
        assert {client.get("/v1/telemetry").text for _ in range(6)} == {"server-1", "server-2"}
        posted = {client.post("/v1/telemetry", content=b"{}").text for _ in range(4)}
        assert {text.split()[0] for text in posted} == {"server-1", "server-2"}
        streamed = set()
        for _ in range(4):
            with client.stream("GET", "/v1/telemetry/stream") as response:
                streamed.add(next(response.iter_text()).split()[1])
        assert streamed == {"server-1", "server-2"}


def test_the_telemetry_stream_is_not_buffered(balancer: Balancer) -> None:
    """The replica's first event reaches the client while the replica holds the stream open."""
    with balancer.client() as client:
        started = time.monotonic()
        with client.stream("GET", "/v1/telemetry/stream") as response:
            assert response.headers["content-type"] == "text/event-stream"
            first = next(response.iter_text())
        assert first.startswith("data: server-")
        assert time.monotonic() - started < 2.0, "the event waited for the stream's end"


def test_bodies_up_to_the_servers_limit_pass_and_larger_get_413_json(balancer: Balancer) -> None:
    with balancer.client() as client:
        response = client.post("/v1/identify", content=b"x" * MAX_BODY_BYTES)
        assert response.status_code == 200 and response.text.endswith(f" {MAX_BODY_BYTES}")
        response = client.post("/v1/identify", content=b"x" * (MAX_BODY_BYTES + 1))
        assert response.status_code == 413
        assert response.headers["content-type"] == "application/json"
        assert response.json()["error"]["code"] == "payload_too_large"


def test_metrics_are_not_served_to_the_outside(balancer: Balancer) -> None:
    before = sum(len(r.headers) for r in balancer.replicas.values())
    with balancer.client() as client:
        assert client.get("/metrics").status_code == 404
    assert sum(len(r.headers) for r in balancer.replicas.values()) == before


def test_compose_publishes_the_ports_nginx_listens_on() -> None:
    text = NGINX_CONF.read_text()
    listens = set(re.findall(r"^\s*listen (\d+)", text, re.M))
    published = {p.rsplit(":", 1)[1] for p in compose_services()["nginx"]["ports"]}
    assert listens == published == {"8080", "8443"}
    # The certificate files nginx reads are the ones compose mounts.
    mounts = {v.split(":")[1] for v in compose_services()["nginx"]["volumes"]}
    for path in re.findall(r"ssl_certificate(?:_key)? (\S+);", text):
        assert path in mounts
