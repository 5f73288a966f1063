"""Synthetic calibration boards seen by a known camera (intrinsics + lens distortion + pose).

The calibration tests render these and check that ``gangue calibrate`` recovers the camera and the
belt plane they were made with. Rendering runs backwards from each output pixel: undistort it to a
ray, intersect the board plane, sample the printed board; 2x2 supersampling stands in for the
pixel's area so that edges (and so corners) are not aliased.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import BoardSpec

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)


@dataclass(frozen=True)
class PrintedBoard:
    """A board's printed image and the affine map board mm -> print pixel (pixel-centre convention)."""

    image: np.ndarray  # uint8 grey
    px_per_mm: float
    offset_px: tuple[float, float]  # print pixel of the board-frame origin

    def board_to_print(self, xy_mm: np.ndarray) -> np.ndarray:
        return np.asarray(xy_mm, np.float64) * self.px_per_mm + np.asarray(self.offset_px)


def print_board(board: BoardSpec, px_per_square: int = 40, margin_squares: float = 1.0) -> PrintedBoard:
    """The board as printed, with a white margin (the chessboard detector needs a white border)."""
    s = int(px_per_square)
    margin = int(np.rint(margin_squares * s))
    if board.kind == "chessboard":
        nx, ny = board.cols + 1, board.rows + 1  # squares
        img: np.ndarray = np.full((ny * s + 2 * margin, nx * s + 2 * margin), 255, np.uint8)
        for j in range(ny):
            for i in range(nx):
                if (i + j) % 2 == 0:
                    img[margin + j * s : margin + (j + 1) * s, margin + i * s : margin + (i + 1) * s] = 0
    else:
        size = (board.cols * s + 2 * margin, board.rows * s + 2 * margin)
        img = board.charuco_board().generateImage(size, marginSize=margin, borderBits=1)
    # The board-frame origin (first inner corner) lies one square in from the printed grid's corner;
    # pixel centres are integers, so an edge between pixels k-1 and k sits at k - 0.5.
    origin = margin + s - 0.5
    return PrintedBoard(img, s / board.square_mm, (origin, origin))


def pose_matrix(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4x4 transform from a Rodrigues vector and a translation."""
    m = np.eye(4)
    m[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    m[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return m


@functools.lru_cache(maxsize=4)
def _normalised_rays(k: tuple[float, ...], d: tuple[float, ...], w: int, h: int, ss: int) -> np.ndarray:
    """Undistorted normalised coordinates (x, y) of every supersampled pixel, (h*ss, w*ss, 2).

    The same for every view of one camera, hence cached. Undistortion is iterative and slow per point,
    so it runs on a 4-pixel grid and is interpolated: the lens map is smooth, the interpolation error is
    ~1e-3 px.
    """
    step = 4.0
    gu = np.arange(-1.0, w + step, step)
    gv = np.arange(-1.0, h + step, step)
    uu, vv = np.meshgrid(gu, gv)
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    km = np.array(k).reshape(3, 3)
    coarse = cv2.undistortPoints(pix, km, np.array(d), criteria=_UNDISTORT_CRITERIA).reshape(len(gv), len(gu), 2)
    us = (np.arange(w * ss) + 0.5) / ss - 0.5  # sample positions in output-pixel coordinates
    vs = (np.arange(h * ss) + 0.5) / ss - 0.5
    mu, mv = np.meshgrid(((us + 1.0) / step).astype(np.float32), ((vs + 1.0) / step).astype(np.float32))
    fine = cv2.remap(coarse.astype(np.float32), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    rays = np.asarray(fine, np.float64)
    rays.setflags(write=False)
    return rays


def render_board(
    printed: PrintedBoard,
    camera_matrix: np.ndarray,
    dist_coeffs: np.ndarray,
    camera_from_board: np.ndarray,
    image_size: tuple[int, int],
    *,
    background: int = 110,
    noise_sigma: float = 1.5,
    seed: int = 0,
    supersample: int = 2,
) -> np.ndarray:
    """Grey image of the printed board at pose ``camera_from_board`` (4x4, board mm -> camera mm)."""
    w, h = image_size
    ss = int(supersample)
    key_k = tuple(float(v) for v in np.asarray(camera_matrix, np.float64).ravel())
    key_d = tuple(float(v) for v in np.asarray(dist_coeffs, np.float64).ravel())
    norm = _normalised_rays(key_k, key_d, w, h, ss)
    # Ray (x, y, 1) meets the board plane where (bx, by, 1) ~ [r1 r2 t]^-1 (x, y, 1); then board mm ->
    # print pixels. One projective map, applied by OpenCV (numpy on millions of points is slow).
    m = np.asarray(camera_from_board, np.float64)
    h_cam_from_board = np.column_stack([m[:3, 0], m[:3, 1], m[:3, 3]])
    if m[2, 3] <= 0:
        raise ValueError("the board must lie in front of the camera")
    print_from_board = np.array(
        [[printed.px_per_mm, 0.0, printed.offset_px[0]], [0.0, printed.px_per_mm, printed.offset_px[1]], [0, 0, 1]]
    )
    tex = cv2.perspectiveTransform(norm, print_from_board @ np.linalg.inv(h_cam_from_board))
    mapx, mapy = tex[..., 0].astype(np.float32), tex[..., 1].astype(np.float32)
    hi = cv2.remap(
        printed.image, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=int(background)
    )
    img: np.ndarray = cv2.resize(hi.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)  # cv2 stub: integer
    # A print is never pure black/white under real light: keep some contrast headroom for noise.
    img = 30.0 + img * (200.0 / 255.0)
    if noise_sigma > 0:
        img += np.random.default_rng(seed).normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def look_at_board(
    board: BoardSpec, rvec: tuple[float, float, float], distance_mm: float, shift_mm: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """camera_from_board for a board turned by ``rvec`` whose centre lies ``distance_mm`` in front of the
    camera (shifted by ``shift_mm`` in camera x, y)."""
    c, r = board.inner_size
    centre = np.array([(c - 1) * board.square_mm / 2.0, (r - 1) * board.square_mm / 2.0, 0.0])
    rot = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    t = -rot @ centre + np.array([shift_mm[0], shift_mm[1], distance_mm])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = t
    return m


def camera_above_belt(
    centre_mm: tuple[float, float], height_mm: float, tilt_rvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """camera_from_belt (4x4) for a camera ``height_mm`` above belt point ``centre_mm``.

    Belt frame: x along travel, y across, z down into the belt; with no tilt the camera axes are the
    belt axes, so image x grows along travel and image y across.
    """
    rot = cv2.Rodrigues(np.asarray(tilt_rvec, np.float64))[0]  # camera from belt rotation
    centre = np.array([centre_mm[0], centre_mm[1], -height_mm])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ centre
    return m


def belt_homography(camera_matrix: np.ndarray, camera_from_belt: np.ndarray) -> np.ndarray:
    """The true calibration: undistorted (ideal) pixels -> belt mm, normalised to H[2, 2] = 1."""
    m = np.asarray(camera_from_belt, np.float64)
    img_from_belt = np.asarray(camera_matrix, np.float64) @ np.column_stack([m[:3, 0], m[:3, 1], m[:3, 3]])
    h = np.linalg.inv(img_from_belt)
    return np.asarray(h / h[2, 2], np.float64)
