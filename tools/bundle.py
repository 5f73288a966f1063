"""Assemble the offline install bundle of ``make dist``: ``dist/gangue-<version>-bundle.tar.gz``.

    python tools/bundle.py --wheelhouse dist/wheelhouse --out dist

The bundle unpacks to ``gangue-<version>/`` and holds what ``systemd/install.sh`` installs, laid out as in
the source tree, plus the wheels:
- ``wheelhouse/``: the appliance's wheel and every dependency at its ``constraints.txt`` version, so
  ``pip install --no-index --find-links wheelhouse`` needs no network; ``wheelhouse/TARGET`` names the
  Python and machine the wheels are built for (install.sh refuses another);
- ``systemd/`` (the units, sysusers and tmpfiles entries, install.sh), ``constraints.txt``, ``README.md``
  and ``docs/*.md`` from the tree;
- ``config/`` and ``models/``: the wheel's own copy (``appliance/_shipped/``), so the files in /etc and
  /usr/share are the ones the installed package carries.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import sys
import tarfile
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_PREFIX = "appliance/_shipped/"
WHEEL_GLOB = "gangue_appliance-*-py3-none-any.whl"


def target_tag() -> str:
    """The Python and machine the wheels of this interpreter's ``pip download`` are for, e.g. ``cp311 x86_64``."""
    return f"cp{sys.version_info.major}{sys.version_info.minor} {platform.machine()}"


def project_wheel(wheelhouse: Path) -> Path:
    wheels = sorted(wheelhouse.glob(WHEEL_GLOB))
    if len(wheels) != 1:
        raise SystemExit(f"{wheelhouse}: expected one {WHEEL_GLOB}, found {len(wheels)}")
    return wheels[0]


def stage(wheelhouse: Path, dest: Path) -> Path:
    """Lay the bundle out in ``dest/gangue-<version>/`` and return that folder."""
    wheel = project_wheel(wheelhouse)
    version = wheel.name.split("-")[1]
    top = dest / f"gangue-{version}"
    shutil.rmtree(top, ignore_errors=True)
    (top / "wheelhouse").mkdir(parents=True)
    for whl in sorted(wheelhouse.glob("*.whl")):
        shutil.copy2(whl, top / "wheelhouse" / whl.name)
    (top / "wheelhouse" / "TARGET").write_text(target_tag() + "\n", encoding="utf-8")
    with zipfile.ZipFile(wheel) as zf:
        for name in zf.namelist():
            if name.startswith(SHIPPED_PREFIX) and not name.endswith("/"):
                out = top / name[len(SHIPPED_PREFIX) :]
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(zf.read(name))
    shutil.copytree(ROOT / "systemd", top / "systemd")
    for rel in ("README.md", "constraints.txt"):
        shutil.copy2(ROOT / rel, top / rel)
    (top / "docs").mkdir()
    for doc in sorted((ROOT / "docs").glob("*.md")):
        shutil.copy2(doc, top / "docs" / doc.name)
    return top


def pack(top: Path, out_dir: Path) -> Path:
    """``top`` as ``out_dir/<top's name>-bundle.tar.gz`` (files sorted, owned by root)."""

    def owned_by_root(info: tarfile.TarInfo) -> tarfile.TarInfo:
        info.uid = info.gid = 0
        info.uname = info.gname = "root"
        return info

    archive = out_dir / f"{top.name}-bundle.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        for path in sorted(top.rglob("*")):
            tar.add(path, arcname=str(path.relative_to(top.parent)), recursive=False, filter=owned_by_root)
    return archive


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--wheelhouse", type=Path, required=True, help="the appliance's wheel and its dependencies")
    parser.add_argument("--out", type=Path, required=True, help="folder for gangue-<version>/ and the .tar.gz")
    args = parser.parse_args(argv)
    top = stage(args.wheelhouse, args.out)
    archive = pack(top, args.out)
    wheels = len(list((top / "wheelhouse").glob("*.whl")))
    print(f"{archive}: {wheels} wheels for {target_tag()}, {archive.stat().st_size / 1e6:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
