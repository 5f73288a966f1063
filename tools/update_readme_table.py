"""Regenerate the register-map tables in README.md from config/modbus_map.yaml (make readme-table)."""

import subprocess
import sys

readme = open("README.md").read()
table = subprocess.run(
    [sys.executable, "-m", "drivers.plc.register_map"], capture_output=True, text=True, check=True
).stdout
begin = readme.index("<!-- register-map:begin")
begin = readme.index("\n", begin) + 1
end = readme.index("<!-- register-map:end -->")
open("README.md", "w").write(readme[:begin] + table + readme[end:])
