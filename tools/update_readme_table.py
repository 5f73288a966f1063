"""Regenerate the generated tables in README.md (make readme-table): the Modbus register map from
config/modbus_map.yaml and the CAN frames from config/gangue.dbc. Tests check both are current."""

import subprocess
import sys
from pathlib import Path

readme_path = Path(__file__).resolve().parents[1] / "README.md"
readme = readme_path.read_text(encoding="utf-8")
for module, marker in (("drivers.plc.register_map", "register-map"), ("drivers.plc.dbc", "can-dbc")):
    table = subprocess.run([sys.executable, "-m", module], capture_output=True, text=True, check=True).stdout
    begin = readme.index("\n", readme.index(f"<!-- {marker}:begin")) + 1
    end = readme.index(f"<!-- {marker}:end -->")
    readme = readme[:begin] + table + readme[end:]
readme_path.write_text(readme, encoding="utf-8")
