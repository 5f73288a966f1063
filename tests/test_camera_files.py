"""The file-backed camera: a folder or a glob of images, served in sorted order, one per trigger."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from appliance.base.errors import CameraError, CameraNotFoundError, CameraTimeoutError
from appliance.cli import main
from appliance.cli.exits import EX_CONFIG
from drivers.camera import open_camera
from drivers.camera.settings import CameraSettings, FileCameraSettings


def write_images(folder: Path, n: int) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img = np.full((40 + i, 60, 3), 10 * i, np.uint8)  # height tells which file it was
        cv2.imwrite(str(folder / f"img{i:02d}.png"), img)
    (folder / "notes.txt").write_text("not an image")


def files(pattern: str, loop: bool = True) -> CameraSettings:
    return CameraSettings(backend="files", grab_timeout_s=0.2, files=FileCameraSettings(pattern=pattern, loop=loop))


def heights(pattern: str, n: int, loop: bool = True) -> list[int]:
    cam = open_camera(files(pattern, loop))
    try:
        out = []
        for _ in range(n):
            t = cam.trigger()
            frame = cam.grab()
            assert frame.host_time == t
            out.append(frame.image.shape[0])
        return out
    finally:
        cam.shutdown()


def test_folder_serves_images_in_sorted_order_and_loops(tmp_path: Path) -> None:
    write_images(tmp_path / "replay", 3)
    assert heights(str(tmp_path / "replay"), 5) == [40, 41, 42, 40, 41]


def test_glob_and_determinism(tmp_path: Path) -> None:
    write_images(tmp_path, 4)
    pattern = str(tmp_path / "img0[13].png")
    assert heights(pattern, 3) == heights(pattern, 3) == [41, 43, 41]


def test_without_loop_the_end_is_an_error(tmp_path: Path) -> None:
    write_images(tmp_path, 1)
    cam = open_camera(files(str(tmp_path), loop=False))
    cam.trigger()
    cam.grab()
    cam.trigger()
    with pytest.raises(CameraError, match="all image files served"):
        cam.grab()


def test_no_trigger_no_frame(tmp_path: Path) -> None:
    write_images(tmp_path, 1)
    cam = open_camera(files(str(tmp_path)))
    with pytest.raises(CameraTimeoutError):
        cam.grab(0.05)


def test_empty_folder_is_not_found(tmp_path: Path) -> None:
    with pytest.raises(CameraNotFoundError, match="no image matches"):
        open_camera(files(str(tmp_path)))


def test_gangue_camera_grab_with_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_images(tmp_path / "replay", 2)
    cfg = tmp_path / "cam.yaml"
    cfg.write_text(f"camera:\n  backend: files\n  files:\n    pattern: {tmp_path / 'replay'}\n")
    out = tmp_path / "frame.png"
    assert main(["camera", "grab", "--config", str(cfg), "--out", str(out)]) == 0
    assert '"width": 60, "height": 40' in capsys.readouterr().out
    img = cv2.imread(str(out))
    assert img is not None and img.shape == (40, 60, 3)


def test_gangue_camera_grab_names_a_bad_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "cam.yaml"
    cfg.write_text("camera:\n  backend: files\n  widht: 3\n")
    assert main(["camera", "grab", "--config", str(cfg), "--out", str(tmp_path / "f.png")]) == EX_CONFIG
    err = capsys.readouterr().err
    assert "camera.widht" in err and str(cfg) in err
