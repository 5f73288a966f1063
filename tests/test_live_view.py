"""The live view's ring (bounded by count and bytes, frames held only until their crop is cut, pictures
saved with retention), the HTTP endpoint's authentication (token, cookie, basic over TLS) and the
configuration's refusal to listen beyond loopback without it."""

from __future__ import annotations

import base64
import json
import os
import ssl
import subprocess
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from appliance.base.errors import ConfigError
from appliance.config import HttpAuthSettings, HttpSettings, HttpTlsSettings, LiveViewSettings, config_from_dict
from appliance.service.live_view import LiveView
from appliance.service.pipeline import TargetEvent
from appliance.service.web import WebServer
from appliance.spool import RecognitionTarget
from drivers.plc import GraspTarget

REQUIRED = {"spool": {"directory": "/s"}, "calibration": {"file": "/c.yaml"}}


def recognition(tid: str, side: int = 64) -> RecognitionTarget:
    image = np.full((side, side, 3), 90, np.uint8)
    polygon = np.array([[8, 8], [side - 8, 8], [side - 8, side - 8], [8, side - 8]], np.float64)
    return RecognitionTarget(tid, "gangue", 1, 0, (0.0, 0.0), polygon, image, time.time())


def feed(live: LiveView, tid: str, frame: np.ndarray, kind: str = "located", side: int = 64) -> RecognitionTarget:
    """A claimed event and the outcome ``kind`` of target ``tid``, as the service emits them."""
    import weakref

    target = recognition(tid, side)
    live.on_event(TargetEvent("claimed", tid, time.monotonic(), {"target": weakref.ref(target)}))
    data: dict[str, Any] = {"image": weakref.ref(frame), "box": (100, 50, 300, 250), "inliers": 40}
    if kind == "located":
        grasp = GraspTarget(tid, 10.0, 20.0, 30.0, 50.0, 20.0, 1, 0, time.time())
        outline = np.array([[150, 100], [250, 100], [250, 200], [150, 200]], np.float64)
        data |= {"grasp": grasp, "polygon": outline, "timings_ms": {"total": 12.5}}
    else:
        data["reason"] = "too_few_inliers"
    live.on_event(TargetEvent(kind, tid, time.monotonic(), data))
    return target


def settings(**kw: Any) -> LiveViewSettings:
    return LiveViewSettings(**kw)


def frame() -> np.ndarray:
    return np.full((480, 640, 3), 40, np.uint8)


def test_ring_keeps_the_newest_targets_up_to_the_count() -> None:
    live = LiveView(settings(targets=3), Path("/nonexistent"))
    f = frame()
    for i in range(5):
        feed(live, f"t{i}", f)
    assert live.ids() == ["t4", "t3", "t2"]
    assert live.evicted == 2
    doc = live.state()
    assert [t["id"] for t in doc["targets"]] == ["t4", "t3", "t2"]
    t4 = doc["targets"][0]
    assert t4["state"] == "located" and t4["class"] == "gangue" and t4["inliers"] == 40
    assert t4["pose"] == {"x_mm": 10.0, "y_mm": 20.0, "angle_deg": 30.0, "length_mm": 50.0, "width_mm": 20.0}
    assert set(t4["pictures"]) == {"recognition", "crop"}


def test_ring_stays_within_its_byte_budget() -> None:
    live = LiveView(settings(targets=50, max_mb=2.0), Path("/nonexistent"))
    for i in range(10):
        feed(live, f"t{i}", frame())  # 0.92 MB per frame, each target its own
    assert live.nbytes <= 2_000_000
    assert live.ids() == ["t9", "t8"]
    # A target larger than the whole budget stays, with its text and without pictures.
    big = np.zeros((1200, 1000, 3), np.uint8)
    feed(live, "big", big)
    assert live.ids() == ["big"] and live.nbytes == 0
    described = live.state()["targets"][0]
    assert described["pictures"] == {} and described["pose"] is not None


def test_the_listener_keeps_nothing_the_service_has_let_go() -> None:
    """The event holds weak references: a frame gone before the outcome is not resurrected."""
    import weakref

    live = LiveView(settings(), Path("/nonexistent"))
    gone = frame()
    ref = weakref.ref(gone)
    del gone
    live.on_event(TargetEvent("not_found", "t1", time.monotonic(), {"image": ref, "box": (0, 0, 10, 10)}))
    assert live.state()["targets"][0]["pictures"] == {} and live.nbytes == 0


def test_the_crop_is_cut_off_the_frame_and_drawn_on_request() -> None:
    live = LiveView(settings(), Path("/nonexistent"))
    live.start()
    try:
        f = frame()
        feed(live, "t1", f)
        deadline = time.monotonic() + 5
        crop_bytes = 200 * 200 * 3
        while live.nbytes > 64 * 64 * 3 + crop_bytes and time.monotonic() < deadline:
            time.sleep(0.01)
        assert live.nbytes == 64 * 64 * 3 + crop_bytes  # the 0.92 MB frame is let go once the crop is cut
        jpeg = live.picture("t1", "crop")
        assert jpeg is not None
        crop = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert crop.shape == (200, 200, 3)
        b, g, r = (int(v) for v in crop[50, 100])  # on the outline found: (150, 100) in the frame
        assert g > 150 and r < 100 and b < 100, (b, g, r)
        assert tuple(int(v) for v in crop[5, 5]) == pytest.approx((40, 40, 40), abs=6)  # the frame, undrawn
        rec = live.picture("t1", "recognition")
        assert rec is not None and cv2.imdecode(np.frombuffer(rec, np.uint8), cv2.IMREAD_COLOR).shape == (64, 64, 3)
        assert live.picture("t1", "crop") is jpeg  # encoded once, kept with the target
        assert live.picture("nobody", "crop") is None and live.picture("t1", "other") is None
    finally:
        live.stop()


def test_saved_pictures_of_refused_targets_with_retention(tmp_path: Path) -> None:
    live = LiveView(settings(save_images="failed", save_dir=tmp_path / "img", save_max_mb=1.0), tmp_path)
    live.start()
    try:
        feed(live, "ok1", frame())
        for i in range(3):
            feed(live, f"bad{i}", frame(), kind="not_found")
        deadline = time.monotonic() + 10
        while live.saved_files < 9 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        live.stop()
    names = sorted(p.name for p in (tmp_path / "img").iterdir())
    assert "bad2.crop.jpg" in names and "bad2.recognition.jpg" in names and "bad2.json" in names
    assert not any(n.startswith("ok1") for n in names)
    described = json.loads((tmp_path / "img" / "bad2.json").read_text())
    assert described["state"] == "not_found" and described["reason"] == "too_few_inliers"

    # Retention at start: files past save_max_age_days go, then the oldest beyond save_max_mb.
    now = time.time()
    old, big = tmp_path / "img" / "old.crop.jpg", tmp_path / "img" / "big.crop.jpg"
    old.write_bytes(b"x" * 10)
    big.write_bytes(b"x" * 1_200_000)
    os.utime(old, (now - 30 * 86400, now - 30 * 86400))
    os.utime(big, (now - 3600, now - 3600))
    again = LiveView(settings(save_images="all", save_dir=tmp_path / "img", save_max_mb=1.0), tmp_path)
    again.start()
    again.stop()
    left = sorted(p.name for p in (tmp_path / "img").iterdir())
    assert left == names


# -- the endpoint -----------------------------------------------------------------------------------
def _get(
    url: str, headers: dict[str, str] | None = None, context: ssl.SSLContext | None = None
) -> tuple[int, Any, bytes]:
    """(status, headers, body); a redirect is answered, not followed."""
    opener = urllib.request.build_opener(urllib.request.HTTPSHandler(context=context), _NoRedirect())
    try:
        with opener.open(urllib.request.Request(url, headers=headers or {}), timeout=5) as resp:
            return resp.status, resp.headers, resp.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers, exc.read()


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


def _server(http: HttpSettings, live: LiveView | None = None) -> WebServer:
    srv = WebServer(http, lambda: "# metrics\n", lambda: (True, {"status": "ok"}), live)
    srv.start()
    return srv


@pytest.fixture
def token_file(tmp_path: Path) -> Path:
    path = tmp_path / "token"
    path.write_text("s3cret-token\n", encoding="utf-8")
    return path


@pytest.fixture
def token_server(token_file: Path, tmp_path: Path) -> Iterator[WebServer]:
    http = HttpSettings(host="127.0.0.1", port=0, auth=HttpAuthSettings(token_file=token_file))
    srv = _server(http, LiveView(settings(), tmp_path))
    yield srv
    srv.stop()


def test_token_is_asked_on_every_path(token_server: WebServer) -> None:
    url = token_server.url
    for path in ("/", "/live.json", "/health", "/metrics", "/live/t1/crop.jpg"):
        code, headers, _ = _get(url + path)
        assert code == 401, path
        assert headers["WWW-Authenticate"].startswith("Bearer")
        code, _, _ = _get(url + path, {"Authorization": "Bearer wrong"})
        assert code == 401, path
    code, _, body = _get(url + "/health", {"Authorization": "Bearer s3cret-token"})
    assert code == 200 and json.loads(body) == {"status": "ok"}
    code, _, body = _get(url + "/", {"Authorization": "Bearer s3cret-token"})
    assert code == 200 and b"gangue live view" in body
    code, _, _ = _get(url + "/live/t1/crop.jpg", {"Authorization": "Bearer s3cret-token"})
    assert code == 404  # authenticated; no such target


def test_browser_token_link_sets_a_cookie(token_server: WebServer) -> None:
    code, headers, _ = _get(token_server.url + "/?token=s3cret-token")
    assert code == 303 and headers["Location"] == "/"
    cookie = headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
    code, _, _ = _get(token_server.url + "/live.json", {"Cookie": cookie.split(";")[0]})
    assert code == 200
    code, _, _ = _get(token_server.url + "/?token=nope")
    assert code == 401


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True,
    )  # fmt: skip
    return cert, key


def test_basic_auth_over_tls(tmp_path: Path) -> None:
    cert, key = _self_signed(tmp_path)
    password = tmp_path / "password"
    password.write_text("correct horse\n", encoding="utf-8")
    auth = HttpAuthSettings(basic_user="operator", basic_password_file=password)
    http = HttpSettings(host="127.0.0.1", port=0, auth=auth, tls=HttpTlsSettings(cert_file=cert, key_file=key))
    srv = _server(http)
    try:
        assert srv.url.startswith("https://")
        ctx = ssl.create_default_context(cafile=str(cert))
        code, headers, _ = _get(srv.url + "/health", context=ctx)
        assert code == 401 and headers["WWW-Authenticate"].startswith("Basic")
        good = "Basic " + base64.b64encode(b"operator:correct horse").decode()
        bad = "Basic " + base64.b64encode(b"operator:wrong").decode()
        assert _get(srv.url + "/health", {"Authorization": bad}, ctx)[0] == 401
        assert _get(srv.url + "/health", {"Authorization": good}, ctx)[0] == 200
    finally:
        srv.stop()


def test_without_auth_on_loopback_everything_answers(tmp_path: Path) -> None:
    srv = _server(HttpSettings(host="127.0.0.1", port=0), LiveView(settings(), tmp_path))
    try:
        assert _get(srv.url + "/")[0] == 200
        code, _, body = _get(srv.url + "/live.json")
        assert code == 200 and json.loads(body)["targets"] == []
        assert _get(srv.url + "/nothing")[0] == 404
    finally:
        srv.stop()


# -- the configuration ------------------------------------------------------------------------------
def test_config_refuses_beyond_loopback_without_auth(token_file: Path) -> None:
    with pytest.raises(ConfigError) as err:
        config_from_dict(REQUIRED | {"service": {"http": {"host": "0.0.0.0"}}}, file="plant.yaml")
    text = str(err.value)
    assert text.startswith("plant.yaml: service.http: host '0.0.0.0' is beyond loopback")
    assert "service.http.auth.token_file" in text and "service.http.tls.cert_file" in text
    with pytest.raises(ConfigError, match=r"needs service\.http\.tls\.cert_file"):
        auth = {"basic_user": "op", "basic_password_file": "/p"}
        config_from_dict(REQUIRED | {"service": {"http": {"host": "0.0.0.0", "auth": auth}}}, file="plant.yaml")
    ok = config_from_dict(
        REQUIRED | {"service": {"http": {"host": "0.0.0.0", "auth": {"token_file": str(token_file)}}}}, file="p.yaml"
    )
    assert ok.service.http.auth.token_file == token_file
    assert config_from_dict(REQUIRED, file="x").service.live_view == LiveViewSettings()


def test_an_empty_token_file_is_refused(tmp_path: Path) -> None:
    empty = tmp_path / "token"
    empty.write_text("\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"service\.http\.auth\.token_file: is empty"):
        WebServer(HttpSettings(port=0, auth=HttpAuthSettings(token_file=empty)), str, lambda: (True, {}))
