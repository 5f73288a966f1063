"""The service's import graph stays inside the product: no lab (bench, training, export), no simulator, no torch, no
matplotlib.

Checked in a fresh interpreter, because this test process has imported the simulator and the lab already. The
import contracts of pyproject.toml ([tool.importlinter], `make lint`) check the static graph; this checks what a
running `gangue run` really loads, the backends it can select by name included.
"""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("lab", "simulator", "torch", "matplotlib")

PROBE = """
import json, sys
import appliance.cli
import appliance.service.supervisor
from appliance.base.errors import BackendUnavailableError
from appliance.locator import registry as locators
from drivers.camera.base import registry as cameras
from drivers.encoder.base import registry as encoders
from drivers.plc.base import registry as plcs

loaded = []
for reg in (locators, cameras, encoders, plcs):
    for name in reg.names():
        try:
            reg.load(name)
        except BackendUnavailableError:  # an SDK this machine lacks (GenICam): nothing of it was imported
            continue
        loaded.append(f"{reg.kind}:{name}")
print(json.dumps({"loaded": loaded, "modules": sorted(sys.modules)}))
"""


def _probe() -> dict[str, list[str]]:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True, timeout=120)
    result: dict[str, list[str]] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def test_the_service_and_its_backends_never_import_the_lab_the_simulator_or_torch() -> None:
    result = _probe()
    leaked = [m for m in result["modules"] if m.split(".")[0] in FORBIDDEN]
    assert not leaked, f"the service imports {leaked}"
    # The probe did load real backends (not an empty registry that proves nothing).
    assert {"locator:imssp", "locator:classical", "plc:modbus", "plc:can", "camera:files"} <= set(result["loaded"])
