"""``gangue bench --compare A B``: two saved runs of the same pairs, level by level, and the pairs whose outcome
changed.

Per method in both runs (or those named with ``--methods``): precision, recall, found and localized of run A
and run B over the pairs both hold, per level and overall, then each pair whose found or localized outcome
differs between the two, with the locator's reason on each side.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from appliance.base.errors import GangueError
from lab.bench.metrics import PairMetrics, summarise
from lab.bench.runner import BenchRun
from lab.bench.saved import read_run

Key = tuple[str, str, int]  # dataset, level, pair index


def pairs_of(run: BenchRun, method: str) -> dict[Key, PairMetrics]:
    return {(r.dataset, r.level, r.index): r.metrics for r in run.records if r.method == method}


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}"


def compare_method(a: dict[Key, PairMetrics], b: dict[Key, PairMetrics], method: str) -> str:
    """The level table and the changed pairs of one method (the pairs in both, in run B's order)."""
    common = [k for k in b if k in a]
    if not common:
        raise GangueError(f"the two runs share no pairs of method {method!r}")
    levels = list(dict.fromkeys((ds, lv) for ds, lv, _ in common))
    lines = [
        f"{method}: {len(common)} pairs in both ({len(a)} / {len(b)} in each); A -> B",
        "",
        "| dataset | level | pairs | P % | R % | found | localized |",
        "|---|---|--:|--:|--:|--:|--:|",
    ]
    rows = [(f"{ds} | {lv}", [k for k in common if k[:2] == (ds, lv)]) for ds, lv in levels] + [("all |", common)]
    for name, keys in rows:
        sa, sb = summarise([a[k] for k in keys]), summarise([b[k] for k in keys])
        found = f"{sum(a[k].found for k in keys)} -> {sum(b[k].found for k in keys)}"
        loc = f"{sum(a[k].success for k in keys)} -> {sum(b[k].success for k in keys)}"
        lines.append(
            f"| {name} | {len(keys)} | {_pct(sa.precision)} -> {_pct(sb.precision)} | "
            f"{_pct(sa.recall)} -> {_pct(sb.recall)} | {found} | {loc} |"
        )
    changed = [k for k in common if (a[k].found, a[k].success) != (b[k].found, b[k].success)]
    lines += ["", f"{len(changed)} of {len(common)} pairs changed found / localized"]
    for ds, lv, i in changed:
        ma, mb = a[(ds, lv, i)], b[(ds, lv, i)]
        lines.append(
            f"  {ds} {lv} pair {i}: found {ma.found} -> {mb.found} ({ma.reason} -> {mb.reason}), "
            f"localized {ma.success} -> {mb.success}"
        )
    return "\n".join(lines) + "\n"


def compare_runs(path_a: Path, path_b: Path, methods: Sequence[str] | None = None) -> str:
    """The comparison text of every method asked for (default: those both runs hold)."""
    run_a, run_b = read_run(path_a).run, read_run(path_b).run
    if methods:
        names = [n.strip() for item in methods for n in item.split(",") if n.strip()]
    else:
        in_a = {m.name for m in run_a.methods}
        names = [m.name for m in run_b.methods if m.name in in_a]
        if not names:
            raise GangueError(f"{path_a} and {path_b} have no method in common; name one with --methods")
    parts = [f"Comparing A = {path_a} with B = {path_b}\n"]
    for name in names:
        a, b = pairs_of(run_a, name), pairs_of(run_b, name)
        for path, got in ((path_a, a), (path_b, b)):
            if not got:
                raise GangueError(f"{path}: no pairs of method {name!r}")
        parts.append(compare_method(a, b, name))
    return "\n".join(parts)
