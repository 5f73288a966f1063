"""The wheel of ``make dist`` runs outside the source tree, and its offline bundle stages what install.sh installs.

Offline throughout: the wheel is built from a copy of the tree with this environment's setuptools
(``--no-build-isolation --no-index``), and pip's configuration and PIP_* variables are cleared so no index
or extra wheel folder is consulted. The fresh venv's dependencies are this environment's own installed
distributions, the runtime set only (the closure of the wheel's Requires-Dist, no extras: no scikit-image,
no pytest), offered through one folder of links added by a .pth file; pip then resolves the wheel against
them with ``-c constraints.txt`` and installs the wheel alone.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from email.parser import Parser
from importlib import metadata
from pathlib import Path

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[1]


def _offline_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_") and k != "PYTHONPATH"}
    env.update(PIP_CONFIG_FILE=os.devnull, PIP_DISABLE_PIP_VERSION_CHECK="1", PYTHONNOUSERSITE="1")
    return env


def _run(cmd: list[str | Path], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=_offline_env(), capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"{cmd} exited {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's wheel, built as ``make dist`` builds it, from a copy of the tree's files that git tracks
    or would track (the build writes build/ and *.egg-info into the copy, not into the tree)."""
    base = tmp_path_factory.mktemp("packaging")
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    src = base / "src"
    for rel in filter(None, listed.split("\0")):
        if (REPO / rel).is_file():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, src / rel)
    out = base / "wheels"
    _run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "--no-index", "-w", out, src],
        cwd=base,
    )
    (built,) = out.glob("gangue_appliance-*-py3-none-any.whl")
    return built


def _runtime_requirements(wheel: Path) -> list[Requirement]:
    with zipfile.ZipFile(wheel) as zf:
        (meta,) = [n for n in zf.namelist() if n.endswith(".dist-info/METADATA")]
        message = Parser().parsestr(zf.read(meta).decode())
    reqs = [Requirement(r) for r in message.get_all("Requires-Dist") or []]
    return [r for r in reqs if r.marker is None or r.marker.evaluate({"extra": ""})]


def _runtime_view(wheel: Path, view: Path) -> list[str]:
    """Links in ``view`` to this environment's installed files of every distribution the wheel needs at run
    time, its dependencies' dependencies included; returns their names."""
    todo, seen = _runtime_requirements(wheel), set[str]()
    view.mkdir()
    while todo:
        req = todo.pop()
        key = canonicalize_name(req.name)
        if key in seen or (req.marker is not None and not req.marker.evaluate({"extra": ""})):
            continue
        seen.add(key)
        dist = metadata.distribution(req.name)
        assert dist.files is not None, f"{req.name}: installed without a RECORD"
        for top in sorted({f.parts[0] for f in dist.files} - {"__pycache__"}):
            if not top.startswith("..") and not (view / top).exists():
                (view / top).symlink_to(Path(str(dist.locate_file(top))))
        todo.extend(Requirement(r) for r in dist.requires or [])
    return sorted(seen)


def _venv_with_wheel(wheel: Path, base: Path) -> Path:
    """A fresh venv in ``base`` with the wheel installed offline against the runtime view; its bin/."""
    deps = _runtime_view(wheel, base / "deps")
    assert "numpy" in deps and "scikit-image" not in deps and "pytest" not in deps, deps
    venv = base / "venv"
    _run([sys.executable, "-m", "venv", venv], cwd=base)
    py = venv / "bin" / "python"
    purelib = Path(_run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=base).stdout.strip())
    (purelib / "gangue_runtime_deps.pth").write_text(f"{base / 'deps'}\n", encoding="utf-8")
    _run(
        [
            py,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-index",
            "--find-links",
            wheel.parent,
            "-c",
            REPO / "constraints.txt",
            "gangue-appliance",
        ],
        cwd=base,
    )
    return venv / "bin"


@pytest.mark.slow
def test_the_installed_wheel_runs_models_list_demo_and_config_check_outside_the_tree(
    wheel: Path, tmp_path: Path
) -> None:
    bin_dir = _venv_with_wheel(wheel, tmp_path)
    run_dir = tmp_path / "run"
    run_dir.mkdir()

    where = _run(
        [
            bin_dir / "python",
            "-c",
            "import sys, appliance, appliance.base.paths as p; print(appliance.__file__); print(p.REPO_ROOT); "
            "print('\\n'.join(sys.path))",
        ],
        cwd=run_dir,
    ).stdout.splitlines()
    assert Path(where[0]).is_relative_to(tmp_path / "venv"), where[0]
    assert Path(where[1]).name == "_shipped" and Path(where[1]).is_relative_to(tmp_path / "venv"), where[1]
    assert not any(Path(p).resolve().is_relative_to(REPO) for p in where[2:] if p), where[2:]

    listed = _run([bin_dir / "gangue", "models", "list"], cwd=run_dir).stdout
    shipped = json.loads((REPO / "models" / "manifest.json").read_text(encoding="utf-8"))["models"]
    assert listed.count("ok (sha256 verified)") == len(shipped), listed
    assert str(Path(where[1]) / "models") in listed

    demo = _run([bin_dir / "gangue", "demo", "--targets", "5", "--quiet", "--state-dir", "state"], cwd=run_dir)
    summary = json.loads(demo.stdout.strip().splitlines()[-1])
    assert summary["targets"] == summary["claimed"] == 5, summary
    assert summary["lost"] == 0 and summary["duplicated"] == 0, summary
    # An idle machine locates all 5. On a CPU shared with other work the service sheds load: a target is then
    # refused for a load reason, never lost, and never for a missing file of the package.
    load_reasons = {"overload", "stale_encoder"}
    assert summary["located"] >= 1 and set(summary["refused"]) <= load_reasons, summary
    assert summary["located"] + sum(summary["refused"].values()) == 5, summary
    assert summary["acked"] == summary["located"] == summary["received_by_plc"], summary

    # The built-in register map and DBC (defaults of plc.*), read from the wheel's package data.
    config = {
        "spool": {"directory": "spool"},
        "calibration": {"file": "state/calibration.yaml"},
        "encoder": {"backend": "can"},
        "plc": {"backend": "can"},
    }
    (run_dir / "appliance.yaml").write_text(yaml.safe_dump(config), encoding="utf-8")
    checked = _run([bin_dir / "gangue", "config", "check", "appliance.yaml"], cwd=run_dir)
    assert checked.stdout.strip() == "appliance.yaml: ok", checked.stdout


def test_the_bundle_holds_what_install_sh_stages(wheel: Path, tmp_path: Path) -> None:
    """tools/bundle.py lays out the wheel's own config/ and models/ beside systemd/, and install.sh run from the
    unpacked bundle stages the unit, the configuration and the models (DESTDIR: nothing outside tmp_path)."""
    wheelhouse = tmp_path / "wheelhouse"
    wheelhouse.mkdir()
    shutil.copy2(wheel, wheelhouse / wheel.name)
    _run(
        [sys.executable, REPO / "tools" / "bundle.py", "--wheelhouse", wheelhouse, "--out", tmp_path / "dist"],
        cwd=tmp_path,
    )
    version = wheel.name.split("-")[1]
    unpacked = tmp_path / "unpacked"
    with tarfile.open(tmp_path / "dist" / f"gangue-{version}-bundle.tar.gz") as tar:
        tar.extractall(unpacked, filter="data")
    top = unpacked / f"gangue-{version}"
    assert (top / "wheelhouse" / wheel.name).is_file()
    tag = (top / "wheelhouse" / "TARGET").read_text(encoding="utf-8").split()
    assert tag[0] == f"cp{sys.version_info.major}{sys.version_info.minor}", tag

    stage = tmp_path / "stage"
    proc = subprocess.run(
        ["sh", str(top / "systemd" / "install.sh")],
        env={**_offline_env(), "DESTDIR": str(stage)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    for rel in (
        "usr/lib/systemd/system/gangue.service",
        "usr/lib/tmpfiles.d/gangue.conf",
        "usr/lib/sysusers.d/gangue.conf",
        "etc/gangue/modbus_map.yaml",
        "etc/gangue/gangue.dbc",
        "usr/share/gangue/constraints.txt",
    ):
        assert (stage / rel).is_file(), rel
    for rel in ("config/modbus_map.yaml", "config/gangue.dbc", "models/manifest.json", "models/xfeat.onnx"):
        assert (top / rel).read_bytes() == (REPO / rel).read_bytes(), rel
    staged_models = stage / "usr/share/gangue/models"
    manifest = json.loads((staged_models / "manifest.json").read_text(encoding="utf-8"))["models"]
    assert all((staged_models / entry["file"]).is_file() for entry in manifest.values())
    conf = yaml.safe_load((stage / "etc/gangue/appliance.yaml").read_text(encoding="utf-8"))
    assert conf["locator"]["imssp"]["onnx"]["models_dir"] == "/usr/share/gangue/models"
