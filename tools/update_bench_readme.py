"""Copy the benchmark summary table of docs/bench-results.md into README.md (between the bench-summary markers)."""

from pathlib import Path

from lab.bench.report import SUMMARY_BEGIN, SUMMARY_END, summary_block

root = Path(__file__).resolve().parents[1]
table = summary_block((root / "docs" / "bench-results.md").read_text(encoding="utf-8"))
readme_path = root / "README.md"
readme = readme_path.read_text(encoding="utf-8")
begin = readme.index(SUMMARY_BEGIN) + len(SUMMARY_BEGIN)
end = readme.index(SUMMARY_END, begin)
readme_path.write_text(readme[:begin] + "\n" + table + "\n" + readme[end:], encoding="utf-8")
