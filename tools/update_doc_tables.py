"""Regenerate the generated blocks of docs/ (`make doc-tables`); tests check that each is current.

- docs/integrator.md: the Modbus register map (from config/modbus_map.yaml, `python -m drivers.plc.register_map`)
  and the CAN frames (from config/gangue.dbc, `python -m drivers.plc.dbc`);
- docs/benchmark.md: the summary table of the committed results file docs/bench-results.md;
- docs/bench-plots/: the P-R curves and the latency plot of its JSON, docs/bench-results.json (lab/plots, matplotlib).
"""

import json
import subprocess
import sys
from pathlib import Path

from lab.bench.report import SUMMARY_BEGIN, SUMMARY_END, summary_block, write_plots

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def replace_between(text: str, begin_marker: str, end_marker: str, block: str) -> str:
    """``text`` with everything between the line holding ``begin_marker`` and ``end_marker`` replaced."""
    begin = text.index("\n", text.index(begin_marker)) + 1
    end = text.index(end_marker, begin)
    return text[:begin] + block + text[end:]


def update_integrator() -> None:
    path = DOCS / "integrator.md"
    text = path.read_text(encoding="utf-8")
    for module, marker in (("drivers.plc.register_map", "register-map"), ("drivers.plc.dbc", "can-dbc")):
        table = subprocess.run(
            [sys.executable, "-m", module], capture_output=True, text=True, check=True, cwd=ROOT
        ).stdout
        text = replace_between(text, f"<!-- {marker}:begin", f"<!-- {marker}:end -->", table)
    path.write_text(text, encoding="utf-8")


def update_benchmark() -> None:
    path = DOCS / "benchmark.md"
    table = summary_block((DOCS / "bench-results.md").read_text(encoding="utf-8"))
    text = path.read_text(encoding="utf-8")
    path.write_text(replace_between(text, SUMMARY_BEGIN, SUMMARY_END, table + "\n"), encoding="utf-8")


def update_bench_plots(results: Path = DOCS / "bench-results.json", out: Path = DOCS / "bench-plots") -> list[Path]:
    """Redraw the committed run's plots from its JSON (no matching): ``pr_*.png`` and ``latency.png``."""
    return write_plots(json.loads(results.read_text(encoding="utf-8")), out)


if __name__ == "__main__":
    update_integrator()
    update_benchmark()
    for written in update_bench_plots():
        print(f"wrote {written.relative_to(ROOT)}")
