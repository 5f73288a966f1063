"""``gangue enhance``: the improved MSRCR of appliance/enhance.py on one image, optionally compared."""

from __future__ import annotations

import argparse
from pathlib import Path

from appliance.base.errors import GangueError
from appliance.cli.exits import EXIT_OK


def cmd_enhance(args: argparse.Namespace) -> int:
    import cv2

    from appliance.enhance import MsrcrSettings, compare, format_table, improved_msrcr, side_by_side, write_image

    if not args.image.is_file():
        raise GangueError(f"{args.image}: no such image file")
    image = cv2.imread(str(args.image), cv2.IMREAD_ANYCOLOR)  # 8-bit, grey stays grey
    if image is None:
        raise GangueError(f"{args.image}: cannot read image (not an image file OpenCV can decode?)")
    settings = MsrcrSettings() if args.gamma is None else MsrcrSettings(gamma=args.gamma)
    out: Path = args.out or args.image.with_name(f"{args.image.stem}_imsrcr.png")
    written = [out]
    if args.compare:
        plain, improved = compare(image, settings)
        print(format_table((plain, improved)))
        print(f"(each against the original {args.image.name}; gamma {settings.gamma:g})")
        panels = [
            ("original", image),
            (f"MSRCR {plain.psnr_db:.1f} dB / {plain.ssim:.3f}", plain.image),
            (f"improved g={settings.gamma:g} {improved.psnr_db:.1f} dB / {improved.ssim:.3f}", improved.image),
        ]
        enhanced = improved.image
        written.append(out.with_name(f"{out.stem}_compare.png"))
        write_image(written[1], side_by_side(panels))
    else:
        enhanced = improved_msrcr(image, settings)
    write_image(out, enhanced)
    for path in written:
        print(f"wrote {path}")
    return EXIT_OK


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    enhance = subparsers.add_parser("enhance", help="enhance one image with the improved MSRCR (optionally compare)")
    enhance.add_argument("image", type=Path)
    enhance.add_argument("--out", type=Path, help="enhanced image (default IMAGE stem + _imsrcr.png)")
    enhance.add_argument("--compare", action="store_true", help="also plain MSRCR: PSNR/SSIM table, side-by-side PNG")
    enhance.add_argument("--gamma", type=float, default=None, help="Eq. 2 power-law exponent (default 4)")
    enhance.set_defaults(func=cmd_enhance)
