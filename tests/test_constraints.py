"""constraints.txt, the exact dependency versions every install of this tree uses (`make lock`): it must
satisfy pyproject.toml's ranges, pin every requirement, and be what the environment running the tests has."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
CONSTRAINTS = REPO / "constraints.txt"


def _pins() -> dict[str, str]:
    pins: dict[str, str] = {}
    for lineno, raw in enumerate(CONSTRAINTS.read_text(encoding="utf-8").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep and name and version, f"constraints.txt:{lineno}: {raw!r} is not NAME==VERSION"
        Version(version)  # raises InvalidVersion naming the text
        key = canonicalize_name(name)
        assert key not in pins, f"constraints.txt:{lineno}: {name} pinned twice"
        pins[key] = version
    return pins


def _requirements() -> dict[str, list[Requirement]]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    groups = {"dependencies": [Requirement(r) for r in project["dependencies"]]}
    for extra, reqs in project.get("optional-dependencies", {}).items():
        groups[f"[{extra}]"] = [Requirement(r) for r in reqs]
    return groups


def test_every_requirement_is_pinned_within_its_range() -> None:
    pins = _pins()
    problems = []
    for group, reqs in _requirements().items():
        for req in reqs:
            key = canonicalize_name(req.name)
            if key not in pins:
                problems.append(f"{group}: {req} has no pin in constraints.txt")
            elif not req.specifier.contains(pins[key], prereleases=True):
                problems.append(f"{group}: {req} excludes the pin {req.name}=={pins[key]}")
    assert not problems, "\n".join(problems) + "\n(run `make lock`)"


def test_this_environment_has_the_pinned_versions() -> None:
    """What the suite runs with is what the sorter will get (the Makefile installs with -c constraints.txt)."""
    pins = _pins()
    runtime = [canonicalize_name(r.name) for r in _requirements()["dependencies"]]
    installed = {
        canonicalize_name(d.metadata["Name"]): d.version.split("+", 1)[0]
        for d in metadata.distributions()
        if d.metadata["Name"]
    }
    differ = [
        f"{n}: installed {installed[n]}, pinned {v}" for n, v in pins.items() if n in installed and installed[n] != v
    ]
    missing = [n for n in runtime if n not in installed]
    assert not missing, f"runtime dependencies not installed: {missing}"
    assert not differ, "\n".join(differ) + "\n(the environment predates constraints.txt: `make venv` reinstalls)"


def test_write_constraints_renders_this_environment(tmp_path: Path) -> None:
    """The lock tool writes one NAME==VERSION line per distribution here, sorted, without local labels,
    and the file it writes satisfies the checks above (it is the input of the next `make lock`)."""
    out = subprocess.run(
        [sys.executable, str(REPO / "tools" / "write_constraints.py")], capture_output=True, text=True, check=True
    ).stdout
    lines = [ln for ln in out.splitlines() if ln and not ln.startswith("#")]
    names = [ln.split("==", 1)[0] for ln in lines]
    assert names == sorted(names)
    assert all("+" not in ln for ln in lines)
    written = dict(ln.split("==", 1) for ln in lines)
    assert written["numpy"] == metadata.version("numpy").split("+", 1)[0]
    assert "gangue-appliance" not in written and "pip" not in written
