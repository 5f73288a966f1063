"""Where the shipped files live: the configuration examples, the register map and DBC, the models.

In the source tree they are the repository's ``config/`` and ``models/``. A wheel carries the same two
folders as package data, ``appliance/_shipped/config`` and ``appliance/_shipped/models`` (``setup.py``
copies them there at build time), so an installed appliance finds them without the source tree.
"""

from __future__ import annotations

from pathlib import Path

# The folder of an installed wheel's copy of config/ and models/; absent in the source tree.
INSTALLED_ROOT = Path(__file__).resolve().parents[1] / "_shipped"
# The folder holding config/ and models/: the repository's root in the source tree, INSTALLED_ROOT in a wheel.
REPO_ROOT = INSTALLED_ROOT if INSTALLED_ROOT.is_dir() else Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO_ROOT / "config"
MODELS_DIR = REPO_ROOT / "models"
