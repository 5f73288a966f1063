"""The GenICam backend against Debian's GigE Vision simulator, ``arv-fake-gv-camera-0.8``, on 127.0.0.1.

The simulator is a real GigE Vision device over UDP (GVCP control, GVSP stream): discovery,
configuration, software trigger, hardware trigger line, and a simulator SIGKILLed mid-run and
started again (typed error, fail-fast backoff, recovery with the settings applied again).

Skips with the reason when the simulator or PyGObject/Aravis is missing, except under CI (the CI
environment variable set), where that FAILS: `make test` installs them (APT_PACKAGES and the aravis
extra). 127.0.0.1 only; GVCP's port 3956 is fixed, so these tests must not run in parallel.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import pytest

from appliance.base.errors import CameraDisconnectedError, CameraError, CameraNotFoundError, CameraTimeoutError
from drivers.camera import registry
from drivers.camera.settings import AravisCameraSettings, CameraSettings

SIMULATOR = "arv-fake-gv-camera-0.8"
SERIAL = "GANGUE-SIM1"
GVCP_PORT = 3956  # GigE Vision control port: fixed by the standard


def require_aravis() -> str:
    """The simulator's path; skip without it or without PyGObject/Aravis, but FAIL under CI."""
    path = shutil.which(SIMULATOR)
    problem = "" if path else f"{SIMULATOR} not installed (apt-get install aravis-tools)"
    if not problem:
        try:
            registry.load("aravis")
        except CameraError as exc:
            problem = str(exc)
    if problem:
        if os.environ.get("CI"):
            pytest.fail(f"{problem}, but CI is set: `make test` installs it")
        pytest.skip(f"{problem} (`make test` as root installs it); under CI this fails")
    assert path is not None
    return path


def _port_taken() -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", GVCP_PORT))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            return True
        raise
    finally:
        s.close()
    return False


class Simulator:
    """One ``arv-fake-gv-camera-0.8`` process on 127.0.0.1, killed and restarted at will."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        assert not _port_taken(), f"UDP 127.0.0.1:{GVCP_PORT} is taken: another GigE Vision simulator is running"
        self.proc = subprocess.Popen(
            [self.path, "-i", "127.0.0.1", "-s", SERIAL], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 10
        while not _port_taken():  # up once it has bound the GVCP port
            assert self.proc.poll() is None, f"{SIMULATOR} exited with {self.proc.returncode}"
            assert time.monotonic() < deadline, f"{SIMULATOR} did not bind 127.0.0.1:{GVCP_PORT}"
            time.sleep(0.01)

    def kill(self) -> None:
        """SIGKILL: no goodbye on the wire, as when a cable is pulled or the camera loses power."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.proc = None


@pytest.fixture(scope="module")
def simulator() -> Iterator[Simulator]:
    sim = Simulator(require_aravis())
    sim.start()
    try:
        yield sim
    finally:
        sim.kill()


@pytest.fixture
def sim(simulator: Simulator) -> Simulator:
    if simulator.proc is None:  # a failed disconnect test must not take the others with it
        simulator.start()
    return simulator


def settings(**over: Any) -> CameraSettings:
    aravis = over.pop("aravis", {})
    base: dict[str, Any] = {"backend": "aravis", "grab_timeout_s": 2.0, "width": 320, "height": 240}
    base.update(over)
    return CameraSettings(**base, aravis=AravisCameraSettings(**{"device": "127.0.0.1", **aravis}))


@pytest.fixture
def opened(sim: Simulator, request: pytest.FixtureRequest) -> Iterator[Any]:
    cam = registry.load("aravis")(getattr(request, "param", settings()))
    cam.open()
    try:
        yield cam
    finally:
        cam.shutdown()


def test_discovery_lists_the_simulator(sim: Simulator) -> None:
    from drivers.camera.aravis import list_devices

    found = [d for d in list_devices() if d.serial == SERIAL]
    assert len(found) == 1, list_devices()
    d = found[0]
    assert d.protocol == "GigEVision"
    assert d.address == "127.0.0.1"
    assert d.device_id.endswith(SERIAL)


def test_opens_by_serial_through_discovery(sim: Simulator) -> None:
    cam = registry.load("aravis")(settings(aravis={"device": SERIAL}))
    cam.open()
    try:
        cam.trigger()
        assert cam.grab().image.shape == (240, 320, 3)
    finally:
        cam.shutdown()


@pytest.mark.parametrize(
    "opened",
    [settings(width=320, height=240, offset_x=16, offset_y=8, pixel_format="Mono8", exposure_us=2500.0, gain=3.0)],
    indirect=True,
)
def test_configuration_and_software_trigger(opened: Any) -> None:
    cam = opened
    # What the camera reports back over GVCP, not what was asked.
    assert cam.applied == {
        "pixel_format": "Mono8",
        "region": (16, 8, 320, 240),
        "exposure_us": 2500.0,
        "gain": 3.0,
        "trigger_source": "Software",
    }
    frames = []
    for _ in range(3):
        before = time.monotonic()
        t = cam.trigger()
        frame = cam.grab()
        assert before <= t <= time.monotonic()
        assert frame.host_time == t  # software trigger: the host time of the trigger command
        assert frame.image.shape == (240, 320, 3)
        assert frame.camera_time is not None and frame.camera_time > 0
        frames.append(frame)
    assert [f.frame_id for f in frames] == [1, 2, 3]
    cam_times = [f.camera_time for f in frames]
    assert cam_times == sorted(cam_times) and len(set(cam_times)) == 3


@pytest.mark.parametrize("fmt", ["RGB8", "BayerRG8"])
def test_colour_formats_arrive_as_bgr_of_the_configured_size(sim: Simulator, fmt: str) -> None:
    cam = registry.load("aravis")(settings(pixel_format=fmt, width=256, height=128))
    cam.open()
    try:
        assert cam.applied["pixel_format"] == fmt
        cam.trigger()
        img = cam.grab().image
        assert img.shape == (128, 256, 3)
        assert img.dtype.name == "uint8"
    finally:
        cam.shutdown()


@pytest.mark.parametrize(
    ("over", "words"),
    [
        ({"pixel_format": "YUV422_8"}, ["camera.pixel_format", "Mono8"]),
        ({"pixel_format": "Mono16"}, ["not supported", "Mono8"]),
        ({"width": 4096, "height": 240}, ["does not fit", "2048x2048"]),
        ({"exposure_us": 5e7}, ["camera.exposure_us", "range"]),
        ({"trigger": "hardware", "aravis": {"trigger_line": "Line7"}}, ["camera.aravis.trigger_line", "Line0"]),
    ],
)
def test_refused_settings_name_the_key(sim: Simulator, over: dict[str, Any], words: list[str]) -> None:
    cam = registry.load("aravis")(settings(**over))
    with pytest.raises(CameraError) as err:
        cam.open()
    assert not isinstance(err.value, CameraNotFoundError | CameraDisconnectedError)
    for w in words:
        assert w in str(err.value)
    # The refused camera was released at once: the next one opens.
    ok = registry.load("aravis")(settings(pixel_format="Mono8"))
    ok.open()
    ok.shutdown()


def test_grab_without_trigger_times_out_then_works(opened: Any) -> None:
    t0 = time.monotonic()
    with pytest.raises(CameraTimeoutError):
        opened.grab(0.2)
    assert 0.15 < time.monotonic() - t0 < 1.5
    opened.trigger()
    assert opened.grab().image.shape == (240, 320, 3)


def test_trigger_is_not_held_up_by_a_grab_waiting_on_another_thread(opened: Any) -> None:
    # The service's grab thread waits for frames while the control thread triggers on encoder ticks.
    got: list[Any] = []
    waiter = threading.Thread(target=lambda: got.append(opened.grab(2.0)))
    waiter.start()
    time.sleep(0.3)  # the grab is waiting now
    t0 = time.monotonic()
    opened.trigger()
    trigger_s = time.monotonic() - t0
    waiter.join(3.0)
    assert trigger_s < 0.2, f"trigger waited {trigger_s:.3f} s for the grab"
    assert got and got[0].image.shape == (240, 320, 3)


@pytest.mark.parametrize("opened", [settings(trigger="hardware")], indirect=True)
def test_hardware_trigger_waits_for_the_line(opened: Any) -> None:
    assert opened.applied["trigger_source"] == "Line0"
    opened.trigger()  # no software trigger is sent: the encoder drives Line0, idle on the simulator
    with pytest.raises(CameraTimeoutError):
        opened.grab(0.3)


def test_missing_camera_is_not_found_and_lists_what_is_there(sim: Simulator) -> None:
    cam = registry.load("aravis")(settings(aravis={"device": "NO-SUCH-CAMERA"}))
    with pytest.raises(CameraNotFoundError) as err:
        cam.open()
    assert "NO-SUCH-CAMERA" in str(err.value)
    assert SERIAL in str(err.value)  # the cameras that were found


def test_simulator_killed_mid_run_then_restarted(sim: Simulator) -> None:
    # Opened by serial: each reconnect attempt is one discovery round (about 1 s) when it is down.
    s = settings(pixel_format="Mono8", reconnect_delay_s=0.2, reconnect_delay_max_s=0.4, aravis={"device": SERIAL})
    cam: Any = registry.load("aravis")(s)
    cam.open()
    try:
        cam.trigger()
        assert cam.grab().image.shape == (240, 320, 3)

        sim.kill()
        t0 = time.monotonic()
        with pytest.raises(CameraDisconnectedError):
            cam.trigger()
            cam.grab()
        assert time.monotonic() - t0 < 8  # Aravis gives up on a GVCP command after ~2.5 s
        assert not cam.connected

        # Within the backoff wait: fails at once, saying when the next attempt is.
        t0 = time.monotonic()
        with pytest.raises(CameraDisconnectedError, match="next reconnect attempt in"):
            cam.trigger()
        assert time.monotonic() - t0 < 0.1

        # Down: each attempt fails; the wait doubles and stays at its cap.
        assert cam.wait_released(15)
        waits = []
        for _ in range(2):
            time.sleep(0.45)
            with pytest.raises(CameraDisconnectedError, match="reconnect failed") as err:
                cam.trigger()
            waits.append(str(err.value).rsplit("next attempt in ", 1)[1])
        assert waits == ["0.40 s", "0.40 s"]

        sim.start()
        deadline = time.monotonic() + 20
        while True:
            try:
                cam.trigger()
                frame = cam.grab()
                break
            except CameraDisconnectedError:
                assert time.monotonic() < deadline, "no recovery within 20 s of the restart"
                time.sleep(0.1)
        assert cam.connected
        assert cam.reconnects == 1
        assert frame.image.shape == (240, 320, 3)  # the settings were applied again
        assert cam.applied["region"] == (0, 0, 320, 240)
        assert frame.frame_id == 2  # frame ids go on across the reconnect
    finally:
        cam.shutdown()


def test_gangue_camera_grab_writes_a_png_of_the_configured_size(sim: Simulator, tmp_path: Path) -> None:
    cfg = tmp_path / "appliance.yaml"
    cfg.write_text(
        "camera:\n  backend: aravis\n  width: 400\n  height: 300\n  pixel_format: Mono8\n"
        "  exposure_us: 4000\n  aravis:\n    device: ''\n"
    )
    out = tmp_path / "frame.png"
    gangue = [sys.executable, "-m", "appliance", "camera"]
    run = subprocess.run(
        [*gangue, "grab", "--config", str(cfg), "--out", str(out)], capture_output=True, text=True, timeout=60
    )
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert (summary["width"], summary["height"]) == (400, 300)
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image is not None and image.shape[:2] == (300, 400)

    listed = subprocess.run([*gangue, "list"], capture_output=True, text=True, timeout=60)
    assert listed.returncode == 0, listed.stderr
    assert SERIAL in listed.stdout and "127.0.0.1" in listed.stdout


def test_backend_missing_pygobject_is_unavailable_not_a_crash() -> None:
    # A Python without gi: a None entry in sys.modules makes `import gi` raise ImportError.
    code = (
        "import sys; sys.modules['gi'] = None\n"
        "import appliance.service.pipeline\n"
        "from appliance.base.errors import BackendUnavailableError\n"
        "from drivers.camera import registry\n"
        "registry.load('files'); registry.load('v4l2')\n"
        "try:\n    registry.load('aravis')\n"
        "except BackendUnavailableError as exc:\n    print(exc)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "camera backend 'aravis'" in run.stdout
    assert "pygobject<3.51" in run.stdout
