"""Write constraints.txt: the exact version of every distribution in a virtual environment that has all of
the project's extras installed (``make lock`` builds that environment fresh and runs this in it).

    python tools/write_constraints.py > constraints.txt

Every pip install of the project (``make test``, ``make demo``, ``make test-export``, systemd/install.sh)
passes ``-c constraints.txt``, so CI and the sorter get the set the suite last passed with. A new numpy,
onnxruntime or ruff then reaches them only through a commit of this file, never unasked (a new release's
type stubs can break mypy on a fresh clone). Local version labels (torch's ``+cpu``) are dropped:
``==2.13.0`` still matches the CPU build, and a machine whose index has only the plain build can use it.
"""

from __future__ import annotations

import sys
from importlib import metadata

from packaging.utils import canonicalize_name

HEADER = """\
# Exact versions of everything the project's environments install (runtime, dev, aravis and export
# extras), resolved together in one fresh environment. Every pip install of this tree passes
# -c constraints.txt, so CI and the sorter get the set the tests last passed with.
# Regenerate with `make lock` (a deliberate upgrade: commit it with a passing `make test` and
# `make test-export`). Written by tools/write_constraints.py.
"""

# pip's own tooling is upgraded by the Makefile and never pinned here; the project itself is installed
# editable from the tree.
SKIP = {"pip", "setuptools", "wheel", "gangue-appliance"}


def pins() -> dict[str, str]:
    """Canonical name -> version (without a local label) of each distribution installed here."""
    out: dict[str, str] = {}
    for dist in metadata.distributions():
        name = dist.metadata["Name"]
        if not name:
            continue
        key = canonicalize_name(name)
        if key in SKIP:
            continue
        out[key] = dist.version.split("+", 1)[0]
    return out


def render(versions: dict[str, str]) -> str:
    return HEADER + "".join(f"{name}=={versions[name]}\n" for name in sorted(versions))


def main() -> int:
    sys.stdout.write(render(pins()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
