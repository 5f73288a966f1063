"""Build hook: the wheel carries the tree's ``config/`` and shipped ``models/`` as ``appliance/_shipped/``.

git holds one copy of them, at the repository's root, where the docs, the tests and ``systemd/install.sh``
find them; an installed wheel finds its copy through ``appliance/base/paths.py``. Everything else is in
``pyproject.toml``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
# The files a running appliance reads: the configuration example, the PLC contract files, and per models
# folder its manifest, ONNX graphs, licences and README (training checkpoints and logs stay in the tree).
SHIPPED = {
    "config": ("appliance.example.yaml", "modbus_map.yaml", "gangue.dbc"),
    "models": ("manifest.json", "*.onnx", "LICENSE*", "README.md"),
    "models/superpoint-superglue": ("manifest.json", "*.onnx", "README.md"),
}
REQUIRED = ("config/modbus_map.yaml", "config/gangue.dbc", "models/manifest.json")


def shipped_files(root: Path = ROOT) -> list[Path]:
    """The shipped files under ``root``, relative to it; raises when one a running appliance needs is missing."""
    missing = [name for name in REQUIRED if not (root / name).is_file()]
    if missing:
        raise SystemExit(f"{root}: shipped files missing: {', '.join(missing)} (build from the source tree)")
    return sorted(
        {p.relative_to(root) for folder, globs in SHIPPED.items() for g in globs for p in (root / folder).glob(g)}
    )


class BuildPyShipped(build_py):
    """build_py, plus the shipped files copied into ``appliance/_shipped`` of the build tree."""

    def run(self) -> None:
        super().run()
        if self.editable_mode:  # an editable install reads them from the tree itself
            return
        target = Path(self.build_lib) / "appliance" / "_shipped"
        shutil.rmtree(target, ignore_errors=True)  # no stale file of an earlier build
        for rel in shipped_files():
            dest = target / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ROOT / rel, dest)


if __name__ == "__main__":
    setup(cmdclass={"build_py": BuildPyShipped})
