"""Regenerate the register-map tables in README.md from config/modbus_map.yaml (make readme-table)."""

import subprocess
import sys
from pathlib import Path

readme_path = Path(__file__).resolve().parents[1] / "README.md"
readme = readme_path.read_text(encoding="utf-8")
table = subprocess.run(
    [sys.executable, "-m", "drivers.plc.register_map"], capture_output=True, text=True, check=True
).stdout
begin = readme.index("\n", readme.index("<!-- register-map:begin")) + 1
end = readme.index("<!-- register-map:end -->")
readme_path.write_text(readme[:begin] + table + readme[end:], encoding="utf-8")
