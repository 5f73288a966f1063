"""``gangue calibrate intrinsics|belt|encoder|check|set``: from images to the file the appliance loads.

Workflow (docs/calibration.md): intrinsics -> encoder -> belt (writes the sorting calibration) ->
check. Every refusal raises CalibrationError, which ``gangue`` prints as ``gangue: error: ...`` with
exit status 2; quality refusals still write the report PNG first, so the technician can see why.
Heavy imports (OpenCV) stay inside the commands: building the parser must be cheap.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from appliance.base.errors import CalibrationError
from appliance.cli.exits import EXIT_OK

DEFAULT_DICT = "DICT_5X5_100"


def _warn(msg: str) -> None:
    print(f"gangue: warning: {msg}", file=sys.stderr)


def _image_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT (e.g. 1440x1080), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"image size must be positive, got {text!r}")
    return w, h


def _board(args: argparse.Namespace) -> Any:
    from calibration.boards import BoardSpec

    return BoardSpec.parse(
        args.board, args.square_mm, args.marker_mm, args.dict, args.legacy_charuco, args.subpix_window
    )


def _plot_wanted(args: argparse.Namespace) -> bool:
    """``--plot FILE`` asked for: refuse at once, before the work, where matplotlib is missing."""
    if args.plot is None:
        return False
    from lab.plots import require_matplotlib

    require_matplotlib("--plot")
    return True


def _write_plot(fig: Any, path: Path) -> None:
    from lab.plots import save_png

    print(f"wrote {save_png(fig, path)}")


def _report_path(args: argparse.Namespace, suffix: str) -> Path:
    if args.report is not None:
        return Path(args.report)
    out = Path(args.out)
    return out.with_name(f"{out.stem}_{suffix}.png")


# --- intrinsics ------------------------------------------------------------------------------------------


def cmd_intrinsics(args: argparse.Namespace) -> int:
    from calibration.intrinsics import calibrate_intrinsics, expand_images, save_fragment
    from calibration.report import intrinsics_report

    plot = _plot_wanted(args)
    board = _board(args)
    patterns = " ".join(args.images)
    paths = expand_images(args.images)
    out = Path(args.out)
    _refuse_full_calibration(out)
    result = calibrate_intrinsics(
        paths,
        board,
        min_views=args.min_views,
        fix_aspect_ratio=args.fix_aspect_ratio,
        zero_tangent=args.zero_tangent,
        fix_k3=args.fix_k3,
        camera_serial=args.camera_serial,
        progress=not args.quiet,
        source=patterns,
    )
    report = _report_path(args, "report")
    intrinsics_report(result, args.max_rms, report)
    k, d = result.intrinsics.camera_matrix, result.intrinsics.dist_coeffs
    print(f"board {board.describe()}: {len(result.views)} of {len(paths)} views used, {len(result.skipped)} skipped")
    for path, why in result.skipped:
        print(f"  skipped {Path(path).name}: {why}")
    for v in result.views:
        print(f"  {Path(v.path).name:<28} {v.rms_px:.3f} px ({len(v.detection.ids)} corners)")
    print(f"camera matrix: fx {k[0, 0]:.3f}  fy {k[1, 1]:.3f}  cx {k[0, 2]:.3f}  cy {k[1, 2]:.3f}")
    print("distortion (k1 k2 p1 p2 k3): " + " ".join(f"{v:.6f}" for v in d.ravel()))
    print(f"RMS reprojection error: {result.rms_px:.4f} px (limit {args.max_rms:g})")
    print(f"wrote {report}")
    if plot:
        from lab.plots.calibration import intrinsics_figure

        _write_plot(intrinsics_figure(result, args.max_rms), args.plot)
    refusal = result.refusal(args.max_rms)
    if refusal:
        raise CalibrationError(patterns, f"{refusal}; nothing written to {out} (see {report})")
    save_fragment(result, out)
    print(f"wrote {out}")
    return EXIT_OK


def _refuse_full_calibration(out: Path) -> None:
    """New intrinsics invalidate a belt homography computed with the old ones: never overwrite one with them."""
    if not out.exists():
        return
    import yaml

    try:
        data = yaml.safe_load(out.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return
    if isinstance(data, dict) and "belt" in data:
        raise CalibrationError(
            str(out),
            "is a sorting calibration: write the intrinsics to their own file and rerun "
            "`gangue calibrate belt --intrinsics FILE --out " + str(out) + "` (the belt depends on them)",
        )


# --- belt ------------------------------------------------------------------------------------------------


def cmd_belt(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from calibration.assemble import existing, missing_values, write_belt_calibration
    from calibration.belt_plane import belt_from_board, belt_from_points, read_points_csv
    from calibration.intrinsics import IntrinsicsFile, load_intrinsics
    from calibration.report import belt_report

    plot = _plot_wanted(args)
    out = Path(args.out)
    base = existing(out, replace_file=args.replace)
    if base is None:
        missing_values(out, args.counts_per_mm, args.recognition_offset_mm)  # refuse before the work, not after
    intr_file: IntrinsicsFile | None = load_intrinsics(args.intrinsics) if args.intrinsics else None
    intr = intr_file.intrinsics if intr_file else None
    intr_size = intr_file.image_size if intr_file else None
    if intr_file is None and base is not None and base.intrinsics is not None:
        # Re-doing the belt after the camera moved: the lens is the same, keep its intrinsics.
        intr, intr_size = base.intrinsics, base.image_size
        print(f"using the intrinsics of {out} (pass --intrinsics FILE for others)")
    image = None
    if args.image is not None:
        image = cv2.imread(str(args.image), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise CalibrationError(str(args.image), "cannot read image (missing, or not an image OpenCV can decode)")
    if args.points is not None:
        px, mm, labels = read_points_csv(args.points)
        if image is not None:
            size = (int(image.shape[1]), int(image.shape[0]))
        elif args.image_size is not None:
            size = args.image_size
        elif intr_size is not None:
            size = intr_size
        else:
            raise CalibrationError(str(args.points), "image size unknown: pass --image, --image-size or --intrinsics")
        result = belt_from_points(px, mm, intr, size, intrinsics_size=intr_size, labels=labels, source=str(args.points))
    else:
        if image is None:
            raise CalibrationError("", "give --image (a board laid flat on the belt) or --points CSV")
        if args.board is None or args.square_mm is None:
            raise CalibrationError(str(args.image), "--board and --square-mm are needed with --image")
        result = belt_from_board(
            image,
            _board(args),
            intr,
            intrinsics_size=intr_size,
            travel_axis=args.travel_axis,
            board_origin_mm=(args.board_origin_mm[0], args.board_origin_mm[1]),
            source=str(args.image),
        )
    report = _report_path(args, "belt_report")
    belt_report(result, image, args.max_rms_mm, report)
    for warn in result.warnings:
        _warn(warn)
    geo = result.geometry()
    w, h = result.image_size
    c = geo.pixels_to_belt(np.array([[(w - 1) / 2.0, (h - 1) / 2.0]]))[0]
    print(
        f"belt calibration from {result.method}: {len(result.image_points)} points, "
        f"{100 * result.coverage:.0f} % of the image covered"
    )
    if "camera_height_mm" in result.details:
        print(
            f"camera {result.details['camera_height_mm']:.1f} mm above the belt, "
            f"{result.details['camera_tilt_deg']:.2f} deg from vertical"
        )
    print(f"image centre at x {c[0]:.1f} y {c[1]:.1f} mm; {geo.mm_per_px_at((float(c[0]), float(c[1]))):.4f} mm/px")
    print(f"residual: RMS {result.rms_mm:.4f} mm, max {result.max_mm:.4f} mm (limit RMS {args.max_rms_mm:g} mm)")
    print(f"wrote {report}")
    if plot:
        from lab.plots.calibration import belt_figure

        _write_plot(belt_figure(result, args.max_rms_mm), args.plot)
    refusal = result.refusal(args.max_rms_mm)
    if refusal:
        raise CalibrationError(str(args.points or args.image), f"{refusal}; nothing written to {out} (see {report})")
    cal = write_belt_calibration(
        out,
        result,
        intrinsics=intr_file,
        counts_per_mm=args.counts_per_mm,
        recognition_offset_mm=args.recognition_offset_mm,
        recognition_mm_per_px=args.recognition_mm_per_px,
        camera_serial=args.camera_serial,
        base=base,
    )
    print(
        f"wrote {out} ({'updated' if base else 'new'}: {cal.counts_per_mm:g} counts/mm, "
        f"recognition offset {cal.recognition_offset_mm:g} mm)"
    )
    return EXIT_OK


# --- encoder ---------------------------------------------------------------------------------------------


def cmd_encoder(args: argparse.Namespace) -> int:
    from calibration.assemble import update_encoder
    from calibration.encoder_scale import read_samples_csv, scale_from_samples, scale_from_two_counts

    if args.plot is not None and args.samples is None:
        raise CalibrationError("", "--plot needs --samples: two readings fit exactly and have no residual to plot")
    plot = _plot_wanted(args)
    positions: list[float] = []
    if args.samples is not None:
        if any(v is not None for v in (args.count_a, args.count_b, args.distance_mm)):
            raise CalibrationError(str(args.samples), "give either --samples or --count-a/--count-b/--distance-mm")
        counts, positions = read_samples_csv(args.samples)
        scale = scale_from_samples(counts, positions, bits=args.counter_bits, source=str(args.samples))
    else:
        if args.count_a is None or args.count_b is None or args.distance_mm is None:
            raise CalibrationError("", "give --count-a, --count-b and --distance-mm, or --samples CSV")
        scale = scale_from_two_counts(args.count_a, args.count_b, args.distance_mm, bits=args.counter_bits)
    for warn in scale.warnings():
        _warn(warn)
    print(
        f"encoder scale ({scale.method}, {scale.samples} readings, {scale.counts} counts over "
        f"{scale.travelled_mm:g} mm): {scale.counts_per_mm:.6f} counts/mm ({scale.mm_per_count:.6f} mm/count)"
    )
    if scale.rms_residual_mm is not None:
        print(
            f"residual: RMS {scale.rms_residual_mm:.4f} mm, max {scale.max_residual_mm:.4f} mm "
            f"(limit RMS {args.max_rms_mm:g} mm)"
        )
    else:
        print("residual: none (two readings fit exactly; use --samples with 3 or more to check)")
    if plot:
        from lab.plots.calibration import encoder_figure

        _write_plot(encoder_figure(positions, scale.residuals_mm, args.max_rms_mm), args.plot)
    if scale.rms_residual_mm is not None and scale.rms_residual_mm > args.max_rms_mm:
        raise CalibrationError(
            str(args.samples),
            f"residual RMS {scale.rms_residual_mm:.3f} mm is above the limit "
            f"{args.max_rms_mm:g} mm: the belt slipped or a reading is wrong; nothing written",
        )
    if args.out is not None:
        update_encoder(Path(args.out), scale)
        print(f"wrote {args.out} (encoder.counts_per_mm updated)")
    return EXIT_OK


# --- check / set -----------------------------------------------------------------------------------------


def cmd_check(args: argparse.Namespace) -> int:
    from calibration.check import check_calibration, format_check
    from calibration.model import load_calibration

    summary = check_calibration(load_calibration(args.calibration))
    if args.json:
        print(json.dumps(summary.as_dict(), indent=2))
    else:
        print(format_check(summary))
    return EXIT_OK


def cmd_set(args: argparse.Namespace) -> int:
    from calibration.assemble import update_values

    cal = update_values(
        Path(args.calibration),
        counts_per_mm=args.counts_per_mm,
        recognition_offset_mm=args.recognition_offset_mm,
        recognition_mm_per_px=args.recognition_mm_per_px,
        camera_serial=args.camera_serial,
    )
    rec = "unknown" if cal.recognition_mm_per_px is None else f"{cal.recognition_mm_per_px:g}"
    print(
        f"wrote {args.calibration}: {cal.counts_per_mm:g} counts/mm, recognition offset "
        f"{cal.recognition_offset_mm:g} mm, recognition image {rec} mm/px"
    )
    return EXIT_OK


# --- parser ----------------------------------------------------------------------------------------------


def _board_args(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument(
        "--board",
        required=required,
        help="chessboard:COLSxROWS (inner corners, e.g. 9x6) or charuco:COLSxROWS (squares, e.g. 7x5)",
    )
    p.add_argument("--square-mm", type=float, required=required, help="side of one printed square, mm")
    p.add_argument("--marker-mm", type=float, help="ChArUco: side of one marker, mm")
    p.add_argument("--dict", default=DEFAULT_DICT, help=f"ChArUco: ArUco dictionary (default {DEFAULT_DICT})")
    p.add_argument(
        "--legacy-charuco",
        action="store_true",
        help="ChArUco board printed by OpenCV < 4.6 (different layout with an even number of rows)",
    )
    p.add_argument(
        "--subpix-window",
        type=int,
        default=0,
        metavar="PX",
        help="half-size of the corner refinement window (default 0: from the square size in the image; "
        "OpenCV's calibration sample uses 11)",
    )


def _value_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--counts-per-mm", type=float, help="encoder counts per mm of travel (gangue calibrate encoder)")
    p.add_argument(
        "--recognition-offset-mm",
        type=float,
        help="belt travel from the recognition frame's origin to the sorting frame's, mm",
    )
    p.add_argument("--recognition-mm-per-px", type=float, help="belt mm per recognition-image pixel, if known")
    p.add_argument("--camera-serial", default=None, help="sorting camera serial number (recorded in the metadata)")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``calibrate`` and its subcommands to the top-level ``gangue`` subparsers."""
    from calibration.belt_plane import DEFAULT_MAX_RMS_MM, TRAVEL_AXES
    from calibration.intrinsics import DEFAULT_MAX_RMS_PX, DEFAULT_MIN_VIEWS

    cal = subparsers.add_parser(
        "calibrate", help="compute and check the sorting calibration (intrinsics, belt, encoder)"
    )
    cs = cal.add_subparsers(dest="calibrate_command", required=True)

    p = cs.add_parser("intrinsics", help="camera matrix and lens distortion from views of a board")
    p.add_argument("--images", nargs="+", required=True, metavar="GLOB", help="image files or quoted glob patterns")
    _board_args(p, required=True)
    p.add_argument("--out", required=True, type=Path, help="intrinsics YAML fragment to write")
    p.add_argument("--report", type=Path, help="report PNG (default OUT stem + _report.png)")
    p.add_argument(
        "--plot", type=Path, help="also plot the residuals into this PNG (matplotlib: the plots or dev extra)"
    )
    p.add_argument("--camera-serial", default="", help="camera serial number (recorded in the metadata)")
    p.add_argument(
        "--min-views",
        type=int,
        default=DEFAULT_MIN_VIEWS,
        help=f"refuse with fewer views showing the board (default {DEFAULT_MIN_VIEWS})",
    )
    p.add_argument(
        "--max-rms",
        type=float,
        default=DEFAULT_MAX_RMS_PX,
        help=f"refuse above this RMS reprojection error, px (default {DEFAULT_MAX_RMS_PX:g})",
    )
    p.add_argument("--fix-aspect-ratio", action="store_true", help="fit fx = fy (square pixels)")
    p.add_argument("--zero-tangent", action="store_true", help="no tangential distortion (p1 = p2 = 0)")
    p.add_argument("--fix-k3", action="store_true", help="no k3 term (few or central views)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_intrinsics)

    p = cs.add_parser("belt", help="belt-plane homography; writes or updates the sorting calibration")
    p.add_argument("--image", type=Path, help="sorting image of a board laid flat on the belt")
    p.add_argument("--points", type=Path, help="CSV of >= 4 surveyed points: u,v,x_mm,y_mm (instead of a board)")
    p.add_argument("--image-size", type=_image_size, help="WIDTHxHEIGHT for --points without --image/--intrinsics")
    _board_args(p, required=False)
    p.add_argument(
        "--travel-axis",
        default="cols",
        choices=TRAVEL_AXES,
        help="which board axis points along travel: cols, rows, reverse-cols, reverse-rows, or the "
        "image direction the belt moves in: right, left, down, up (default cols)",
    )
    p.add_argument(
        "--board-origin-mm",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="belt coordinates of the board's first inner corner (default 0 0)",
    )
    p.add_argument("--intrinsics", type=Path, help="intrinsics YAML (default: those of an existing --out)")
    p.add_argument("--out", required=True, type=Path, help="sorting calibration YAML to write or update")
    p.add_argument("--replace", action="store_true", help="ignore an existing --out instead of merging into it")
    p.add_argument("--report", type=Path, help="report PNG (default OUT stem + _belt_report.png)")
    p.add_argument(
        "--plot", type=Path, help="also plot the residuals into this PNG (matplotlib: the plots or dev extra)"
    )
    p.add_argument(
        "--max-rms-mm",
        type=float,
        default=DEFAULT_MAX_RMS_MM,
        help=f"refuse above this RMS error on the belt, mm (default {DEFAULT_MAX_RMS_MM:g})",
    )
    _value_args(p)
    p.set_defaults(func=cmd_belt)

    p = cs.add_parser("encoder", help="encoder counts per mm of belt travel")
    p.add_argument("--count-a", type=int, help="raw counter when the marker is at the first mark")
    p.add_argument("--count-b", type=int, help="raw counter when the marker is at the second mark")
    p.add_argument("--distance-mm", type=float, help="belt travel between the two marks, mm")
    p.add_argument("--samples", type=Path, help="CSV of readings in travel order: count,position_mm")
    p.add_argument(
        "--counter-bits",
        type=int,
        default=32,
        choices=(16, 24, 32, 48, 64),
        help="width of the wrapping counter (default 32)",
    )
    p.add_argument("--max-rms-mm", type=float, default=1.0, help="refuse a --samples fit above this RMS (default 1)")
    p.add_argument("--out", type=Path, help="update encoder.counts_per_mm in this sorting calibration")
    p.add_argument(
        "--plot",
        type=Path,
        help="with --samples: also plot each reading's residual into this PNG (matplotlib: the plots or dev extra)",
    )
    p.set_defaults(func=cmd_encoder)

    p = cs.add_parser("check", help="print what a calibration means on the belt (mm/px, field of view, offset)")
    p.add_argument("--calibration", required=True, type=Path, help="sorting calibration YAML")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=cmd_check)

    p = cs.add_parser("set", help="change single values of an existing sorting calibration")
    p.add_argument("--calibration", required=True, type=Path, help="sorting calibration YAML")
    _value_args(p)
    p.set_defaults(func=cmd_set)
