"""router-tls.json5 and client-tls.json5 live: a zenoh router opened with the shipped config
(its certificate paths and listen port swapped for the development certificates of
make-dev-certs.sh and a loopback port), clients with client-tls.json5 and one certificate each.
Mutual TLS keeps out a client without a certificate of the CA; the access control lets a drone's
own edge, and no other process, command it."""

from __future__ import annotations

import importlib.util
import json
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh
from deploy_files import DEPLOY, DEV_CERTS, HEALTHCHECK, clean_env, run_tool

from activeface import protocol
from activeface.process import free_port

pytestmark = pytest.mark.integration

ROUTER = DEPLOY / "zenoh" / "router-tls.json5"
CLIENT = DEPLOY / "zenoh" / "client-tls.json5"


def _router_config(
    certs: Path, port: int, acl_edit: Callable[[dict], None] | None = None
) -> zenoh.Config:
    """The shipped router config on 127.0.0.1:``port`` with ``certs``; no plugins (the REST
    plugin is zenohd's, not a library session's). ``acl_edit`` changes the access control."""
    text = ROUTER.read_text().replace("/etc/zenoh/tls/", f"{certs}/")
    text, count = re.subn(r"tls/0\.0\.0\.0:\d+", f"tls/127.0.0.1:{port}", text)
    assert count == 1
    config = zenoh.Config.from_json5(text)
    config.insert_json5("plugins_loading", json.dumps({"enabled": False}))
    config.insert_json5("plugins", "{}")
    if acl_edit is not None:
        acl = json.loads(config.get_json("access_control"))
        acl_edit(acl)
        config.insert_json5("access_control", json.dumps(acl))
    return config


def _client_text(certs: Path, port: int, name: str) -> str:
    """client-tls.json5 with ``name``'s certificate and the router on 127.0.0.1:``port``."""
    text = CLIENT.read_text().replace("/etc/activeface/tls/ca.crt", f"{certs}/ca.crt")
    text = text.replace("/etc/activeface/tls/client.", f"{certs}/{name}.")
    text, count = re.subn(r"tls/zenohd:\d+", f"tls/127.0.0.1:{port}", text)
    assert count == 1
    return text


class Fleet:
    """A TLS router with client sessions opened on demand, each by certificate name."""

    def __init__(
        self, certs: Path, stack: ExitStack, acl_edit: Callable[[dict], None] | None = None
    ):
        self.certs, self.port, self.stack = certs, free_port(), stack
        stack.enter_context(zenoh.open(_router_config(certs, self.port, acl_edit)))

    def client(self, name: str) -> zenoh.Session:
        config = zenoh.Config.from_json5(_client_text(self.certs, self.port, name))
        return self.stack.enter_context(zenoh.open(config))


@contextmanager
def _fleet(certs: Path, acl_edit: Callable[[dict], None] | None = None) -> Iterator[Fleet]:
    with ExitStack() as stack:
        yield Fleet(certs, stack, acl_edit)


class Inbox:
    """What a subscriber received, by payload."""

    def __init__(self) -> None:
        self.payloads: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.payloads.append(sample.payload.to_string())

    def has(self, payload: str) -> bool:
        with self._lock:
            return payload in self.payloads


def _deliver(
    senders: dict[str, zenoh.Session], key: str, inbox: Inbox, control: str, timeout_s: float = 5.0
) -> set[str]:
    """Each sender publishes its name on ``key`` until ``control``'s copy has arrived (so the
    subscriber's declaration has reached the router), then a little longer for the others;
    returns the senders that got through."""
    deadline = time.monotonic() + timeout_s
    while not inbox.has(control):
        assert time.monotonic() < deadline, f"{control}'s publication never arrived"
        for name, session in senders.items():
            session.put(key, name)
        time.sleep(0.05)
    time.sleep(0.3)
    return {name for name in senders if inbox.has(name)}


def test_only_the_drones_own_edge_may_command_it(dev_certs: Path) -> None:
    with _fleet(dev_certs) as fleet:
        inbox = Inbox()
        fleet.client("drone-d1").declare_subscriber(protocol.key("d1", protocol.CMD), inbox)
        senders = {n: fleet.client(n) for n in ("edge-d1", "edge-d2", "drone-d2", "zenohd")}
        got = _deliver(senders, protocol.key("d1", protocol.CMD), inbox, control="edge-d1")
        assert got == {"edge-d1"}
        # edge-d2 is a working edge: it commands its own drone.
        inbox2 = Inbox()
        fleet.client("drone-d2").declare_subscriber(protocol.key("d2", protocol.CMD), inbox2)
        got = _deliver(senders, protocol.key("d2", protocol.CMD), inbox2, control="edge-d2")
        assert got == {"edge-d2"}


def test_the_access_control_is_what_drops_them(dev_certs: Path) -> None:
    """The same sessions through the same router config with access control off: every
    command arrives, so above it was the rules, not the links, that dropped them."""

    def disable(acl: dict) -> None:
        acl["enabled"] = False

    with _fleet(dev_certs, disable) as fleet:
        inbox = Inbox()
        fleet.client("drone-d1").declare_subscriber(protocol.key("d1", protocol.CMD), inbox)
        senders = {n: fleet.client(n) for n in ("edge-d1", "edge-d2", "drone-d2")}
        got = _deliver(senders, protocol.key("d1", protocol.CMD), inbox, control="edge-d1")
        assert got == set(senders)


def test_a_publisher_told_of_the_subscriber_is_still_dropped_at_the_router(
    dev_certs: Path,
) -> None:
    """edge-d2 may here subscribe to d1's keys and receive them (so it learns of d1's cmd
    subscriber and sends to it); the ingress rule on its put alone still drops its command."""

    def edge_d2_receives_d1(acl: dict) -> None:
        (policy,) = [p for p in acl["policies"] if p["subjects"] == ["edge-d2"]]
        policy["rules"] += ["d1-subscribes", "d1-receives"]

    with _fleet(dev_certs, edge_d2_receives_d1) as fleet:
        inbox = Inbox()
        fleet.client("drone-d1").declare_subscriber(protocol.key("d1", protocol.CMD), inbox)
        spy = Inbox()
        edge_d2 = fleet.client("edge-d2")
        edge_d2.declare_subscriber(protocol.key("d1", protocol.CMD), spy)
        senders = {"edge-d1": fleet.client("edge-d1"), "edge-d2": edge_d2}
        got = _deliver(senders, protocol.key("d1", protocol.CMD), inbox, control="edge-d1")
        assert got == {"edge-d1"}
        assert spy.has("edge-d1"), "edge-d2 does receive d1's commands here"


def test_a_drones_camera_reaches_only_its_own_processes(dev_certs: Path) -> None:
    with _fleet(dev_certs) as fleet:
        key = protocol.key("d1", protocol.CAMERA_RGB)
        own, other = Inbox(), Inbox()
        fleet.client("edge-d1").declare_subscriber(key, own)
        fleet.client("edge-d2").declare_subscriber(key, other)
        # Nor may an edge pose as the drone's camera.
        senders = {"drone-d1": fleet.client("drone-d1"), "edge-d1": fleet.client("edge-d1")}
        assert _deliver(senders, key, own, control="drone-d1") == {"drone-d1"}
        assert other.payloads == []


def test_only_the_drones_own_edge_gets_its_hires_frame(dev_certs: Path) -> None:
    with _fleet(dev_certs) as fleet:
        key = protocol.key("d1", protocol.CAMERA_HIRES)
        drone = fleet.client("drone-d1")
        drone.declare_queryable(key, lambda query: query.reply(key, b"frame"))

        def replies(name: str) -> list[bytes]:
            session = fleet.client(name)
            deadline = time.monotonic() + 5.0
            while True:
                got = [r.ok.payload.to_bytes() for r in session.get(key, timeout=1.0) if r.ok]
                if got or time.monotonic() > deadline:
                    return got

        assert replies("edge-d1") == [b"frame"]
        assert [r for r in fleet.client("edge-d2").get(key, timeout=1.0) if r.ok] == []


def _refused(config: zenoh.Config) -> None:
    config.insert_json5("connect/timeout_ms", json.dumps({"client": 1000}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)


def test_mutual_tls_refuses_a_client_without_a_certificate_of_the_ca(
    dev_certs: Path, tmp_path: Path
) -> None:
    with _fleet(dev_certs) as fleet:
        text = _client_text(dev_certs, fleet.port, "edge-d1")
        # No client certificate at all.
        config = zenoh.Config.from_json5(text)
        config.insert_json5("transport/link/tls/connect_certificate", "null")
        config.insert_json5("transport/link/tls/connect_private_key", "null")
        _refused(config)
        # A certificate named edge-d1, from another CA.
        other = tmp_path / "other"
        made = run_tool([str(DEV_CERTS), "--out", str(other), "--drone", "d1"])
        assert made.returncode == 0, made.stderr
        forged = text.replace(f"{dev_certs}/edge-d1.", f"{other}/edge-d1.")
        _refused(zenoh.Config.from_json5(forged))
        # The same file with the right certificate does connect.
        fleet.client("edge-d1")


def test_the_sim_healthcheck_passes_through_the_tls_router(
    dev_certs: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Compose's sim container: its health check queries the drone's camera/hires with the
    drone side's certificate, which the access control allows."""
    spec = importlib.util.spec_from_file_location("activeface_deploy_healthcheck_tls", HEALTHCHECK)
    assert spec and spec.loader
    healthcheck = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(healthcheck)
    clean_env(monkeypatch)
    with _fleet(dev_certs) as fleet:
        config = tmp_path / "zenoh.json5"
        config.write_text(_client_text(dev_certs, fleet.port, "drone-d1"))
        monkeypatch.setenv("ACTIVEFACE_DRONE", "d1")
        monkeypatch.setenv("ACTIVEFACE_ZENOH_CONFIG", str(config))
        drone = fleet.client("drone-d1")
        payload, attachment = protocol.encode_frame(np.zeros((6, 8, 3), dtype=np.uint8), 3, 1)
        key = protocol.key("d1", protocol.CAMERA_HIRES)
        drone.declare_queryable(key, lambda q: q.reply(key, payload, attachment=attachment))
        assert healthcheck.main(["--timeout-s", "3", "sim"]) == 0
        # With another drone's certificate the same check gets no frame.
        config.write_text(_client_text(dev_certs, fleet.port, "drone-d2"))
        assert healthcheck.main(["--timeout-s", "1", "sim"]) == 1
