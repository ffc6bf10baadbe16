"""``activeface demo`` end to end, watched in a real headless browser on its dashboard."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service

from activeface.process import ChildProcess, free_port

pytestmark = pytest.mark.integration

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
ARTIFACTS = Path(__file__).resolve().parents[2] / "build" / "test-artifacts"
CHART_IDS = ("chart-policy", "chart-frame", "chart-recognition", "chart-server")


@pytest.fixture()
def browser() -> Iterator[webdriver.Chrome]:
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        pytest.fail("Debian chromium + chromium-driver are needed (`make test` installs them)")
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    # Without the background-networking flags Chromium keeps dialling Google, which this
    # closed network refuses.
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking", "--disable-sync",
                 "--disable-component-update", "--window-size=1400,1000"):  # fmt: skip
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def _wait_for_link(demo: ChildProcess, timeout_s: float = 300.0) -> str:
    """The dashboard link the demo prints (a token in the URL: the page holds no key)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert demo.returncode is None, f"the demo exited early; see {demo.log_path}"
        if demo.log_path.exists():
            found = re.search(
                r"dashboard: (http://\S+/dashboard\?token=\S+)", demo.log_path.read_text()
            )
            if found:
                return found.group(1)
        time.sleep(0.2)
    raise AssertionError(f"no dashboard link in {demo.log_path} within {timeout_s} s")


def _chart_points(driver: webdriver.Chrome) -> dict[str, int]:
    return {
        chart: int(driver.find_element("id", chart).get_attribute("data-points") or 0)
        for chart in CHART_IDS
    }


def test_demo_flies_missions_and_the_dashboard_fills_live(
    people: list[Path], tmp_path: Path, browser: webdriver.Chrome
) -> None:
    port = free_port()
    out = tmp_path / "demo.json"
    root = tmp_path / "people"  # a copy: the demo writes gallery images into it
    shutil.copytree(people[0].parent, root)
    demo = ChildProcess(
        ["demo", "--people-dir", str(root), "--humans", str(len(people)), "--episodes", "3",
         "--port", str(port), "--json", str(out), "--log-dir", str(tmp_path / "logs"),
         "--max-distance-m", "4.0", "--seed", "3", "--max-steps", "150"],
        tmp_path / "demo.log",
    )  # fmt: skip
    with demo:
        link = _wait_for_link(demo)
        assert link.startswith(f"http://127.0.0.1:{port}/dashboard?token=")
        assert httpx.get(f"http://127.0.0.1:{port}/dashboard").status_code == 401  # no key
        browser.get(link)
        # The link was exchanged for a session cookie, and the address bar lost the token.
        assert browser.current_url == f"http://127.0.0.1:{port}/dashboard"
        first = _chart_points(browser)  # before the sim is up: no mission has flown yet
        deadline = time.monotonic() + 300
        while demo.returncode is None and time.monotonic() < deadline:
            time.sleep(0.5)
            points = _chart_points(browser)
            if min(points.values()) > 0 and browser.find_element("id", "rec-identity").text in {
                p.name for p in people
            }:
                break
        points = _chart_points(browser)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        browser.save_screenshot(str(ARTIFACTS / "dashboard.png"))
        status = demo.wait(timeout_s=600)
    assert status == 0, f"demo failed ({status}); see {demo.log_path}"
    assert first["chart-policy"] == 0
    assert all(count > 0 for count in points.values()), points
    assert browser.find_element("id", "action").text in {
        "stay", "forward", "backward", "left", "right"
    }  # fmt: skip
    frame_width = browser.execute_script("return document.getElementById('frame').naturalWidth")
    assert frame_width > 0, "the camera frame did not load"
    assert (ARTIFACTS / "dashboard.png").stat().st_size > 10_000

    report = json.loads(out.read_text())
    assert len(report["missions"]) == 3
    for mission in report["missions"]:
        assert set(mission) >= {"person", "recognized_as", "confidence", "steps",
                                "recognizer_calls"}  # fmt: skip
        assert mission["recognized_as"] == mission["person"]
        assert 0 < mission["confidence"] <= 1 and mission["recognizer_calls"] >= 1
    # A policy step is milliseconds; a recognition is an upload, a detection and a match.
    latency = report["latency"]
    assert 0 < latency["frame_to_cmd_ms_p50"] < latency["recognition_ms_p50"] < 60_000


def _processes_mentioning(text: str) -> list[int]:
    """Pids whose command line contains ``text`` (from /proc: Linux)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # it ended meanwhile
        if text in cmdline:
            found.append(int(entry.name))
    return found


@contextmanager
def _sigint_handled() -> Iterator[None]:
    """SIGINT handled in this process while the block runs. A test run started in the
    background (`make test &`, nohup) inherits SIGINT ignored, and a child would too: Python
    then installs no KeyboardInterrupt handler and Ctrl-C does nothing. A child started with
    SIGINT handled here gets the default, as from a terminal."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def test_ctrl_c_stops_every_child_and_frees_the_ports(people: list[Path], tmp_path: Path) -> None:
    port = free_port()
    root = tmp_path / "people"
    shutil.copytree(people[0].parent, root)
    logs = tmp_path / "logs"
    demo = ChildProcess(
        ["demo", "--people-dir", str(root), "--humans", str(len(people)), "--episodes", "20",
         "--port", str(port), "--log-dir", str(logs)],
        tmp_path / "demo.log",
    )  # fmt: skip
    with _sigint_handled(), demo:
        deadline = time.monotonic() + 300
        while not (logs / "edge.log").exists():  # the first mission's edge is up
            assert demo.returncode is None, f"the demo exited early; see {demo.log_path}"
            assert time.monotonic() < deadline, "no mission started within 300 s"
            time.sleep(0.2)
        children = _processes_mentioning(str(root)) + _processes_mentioning(f"--port {port}")
        assert len(children) >= 2  # the sim (people root) and the server (its port)
        os.kill(demo.pid, signal.SIGINT)
        assert demo.wait(timeout_s=60) == 130
    leftovers = [
        pid
        for pid in _processes_mentioning(str(root)) + _processes_mentioning(str(logs))
        + _processes_mentioning(f"--port {port}")
        if pid != os.getpid()
    ]  # fmt: skip
    assert leftovers == [], f"child processes outlived the demo: {leftovers}"
    with socket.socket() as sock:
        # SO_REUSEADDR: closed connections may linger in TIME_WAIT; a listener would still block.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))
        sock.listen()  # nobody listens on the server's port any more
