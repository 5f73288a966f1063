"""``gangue status`` against the real ``gangue run`` (ok, then degraded when its PLC goes, then down), against
nothing listening and against an HTTP server that is not the service; ``gangue plc probe`` beside a running
service sees its heartbeat move. The service runs as in tests/test_service_systemd.py
(``tests/service_process.py``)."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path

import pytest
from service_process import GANGUE, GangueRun, Notifications, StaticSorter, free_port

from appliance.cli import main
from appliance.cli.exits import EX_CONFIG, EX_UNAVAILABLE, EXIT_FAILED, EXIT_OK
from appliance.config import HttpAuthSettings, HttpSettings
from appliance.service.web import WebServer


def gangue(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(GANGUE), *args], capture_output=True, text=True, timeout=60)


def wait_for(cond: object, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def sorter(tmp_path: Path) -> Iterator[StaticSorter]:
    s = StaticSorter.build(tmp_path / "sorter")
    yield s
    s.stop()


@pytest.mark.slow
def test_status_of_a_running_service_ok_degraded_down(sorter: StaticSorter, tmp_path: Path) -> None:
    port = free_port()
    config = sorter.config(port)
    notify = Notifications(tmp_path / "notify.sock")
    run = GangueRun(config, notify.path)
    try:
        notify.wait_for("READY=1", 60)
        sorter.write_target("t1")
        wait_for(lambda: run.events("acked") == ["t1"], 30, "t1 acked")
        ok = gangue("status", "--config", str(config))
        lines = ok.stdout.splitlines()
        assert ok.returncode == EXIT_OK, ok.stdout + ok.stderr
        assert lines[0] == f"status: ok (http://127.0.0.1:{port}/health, HTTP 200)"
        assert "plc: modbus connected, 0 queued, 0 in flight, 1 written, 1 acked, 0 dropped, 0 reconnects" in lines
        assert "fault bits: none" in lines
        targets = next(line for line in lines if line.startswith("targets: "))
        assert targets.startswith("targets: 1 claimed, 1 located, ") and "1 acked" in targets
        assert ok.stderr == ""

        probe = gangue("plc", "probe", "--config", str(config), "--wait", "1")
        assert probe.returncode == EXIT_OK, probe.stdout + probe.stderr
        assert any(
            line.startswith("appliance heartbeat: ") and line.endswith("moves (a gangue service is connected)")
            for line in probe.stdout.splitlines()
        ), probe.stdout
        assert any(
            line.startswith("register appliance_status (1, u16, written by the appliance): ") and "running" in line
            for line in probe.stdout.splitlines()
        )

        sorter.plc.stop()  # the PLC (and with it the Modbus encoder) goes away
        wait_for(lambda: gangue("status", "--url", f"127.0.0.1:{port}").returncode == EXIT_FAILED, 30, "degraded")
        degraded = gangue("status", "--url", f"http://127.0.0.1:{port}/")
        lines = degraded.stdout.splitlines()
        assert lines[0] == f"status: degraded (http://127.0.0.1:{port}/health, HTTP 503)"
        assert "degraded: PLC link down" in lines
        assert any(line.startswith("plc: modbus not connected, ") for line in lines)
    finally:
        assert run.terminate() == 0, run.tail()
        notify.close()
    down = gangue("status", "--config", str(config))
    assert down.returncode == EX_UNAVAILABLE
    assert down.stdout == f"status: down (http://127.0.0.1:{port}/health: no answer: Connection refused)\n"
    assert "Traceback" not in down.stderr


def test_status_with_nothing_listening_is_down(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    assert main(["status", "--url", f"http://127.0.0.1:{port}"]) == EX_UNAVAILABLE
    out = capsys.readouterr()
    assert out.out == f"status: down (http://127.0.0.1:{port}/health: no answer: Connection refused)\n"
    assert out.err == ""


def test_status_of_a_server_that_is_not_the_service_is_down(capsys: pytest.CaptureFixture[str]) -> None:
    class NotGangue(BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            body = b"<html>router login</html>\n"
            self.send_response(200)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: object) -> None:
            pass

    server = HTTPServer(("127.0.0.1", 0), NotGangue)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        port = server.server_address[1]
        assert main(["status", "--url", f"http://127.0.0.1:{port}"]) == EX_UNAVAILABLE
    finally:
        server.shutdown()
        server.server_close()
    assert capsys.readouterr().out == (
        f"status: down (http://127.0.0.1:{port}/health: HTTP 200, not a gangue health document: "
        "'<html>router login</html>')\n"
    )


def test_status_refuses_a_configuration_without_a_health_endpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text("service: {http: {enabled: false}}\n")
    assert main(["status", "--config", str(cfg)]) == EX_CONFIG
    err = capsys.readouterr().err
    assert err == (
        f"gangue: configuration error: {cfg}: service.http.enabled: false: the service serves no health endpoint\n"
    )
    cfg.write_text("service: {http: {port: abc}}\n")
    assert main(["status", "--config", str(cfg)]) == EX_CONFIG
    assert (
        capsys.readouterr().err
        == f"gangue: configuration error: {cfg}: service.http.port: expected an integer, got 'abc'\n"
    )


def test_status_sends_the_token_of_an_endpoint_that_asks_for_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret-token\n", encoding="utf-8")
    http = HttpSettings(host="127.0.0.1", port=0, auth=HttpAuthSettings(token_file=token))
    server = WebServer(http, lambda: "", lambda: (True, {"status": "ok", "degraded": [], "counters": {}}))
    server.start()
    try:
        config = tmp_path / "appliance.yaml"
        config.write_text(
            f"service:\n  http:\n    port: {server.port}\n    auth:\n      token_file: {token}\n", encoding="utf-8"
        )
        assert main(["status", "--config", str(config)]) == EXIT_OK
        assert capsys.readouterr().out.startswith("status: ok")
        url = f"http://127.0.0.1:{server.port}"
        assert main(["status", "--url", url]) == EX_UNAVAILABLE
        assert "HTTP 401, the endpoint asks for a token" in capsys.readouterr().out
        assert main(["status", "--url", url, "--token-file", str(token)]) == EXIT_OK
        capsys.readouterr()
        wrong = tmp_path / "wrong"
        wrong.write_text("nope\n", encoding="utf-8")
        assert main(["status", "--url", url, "--token-file", str(wrong)]) == EX_UNAVAILABLE
        assert "asks for a different token" in capsys.readouterr().out
    finally:
        server.stop()
