"""``gangue bench``: method presets, the runner and report in process, the command line, the committed results."""

from __future__ import annotations

import copy
import dataclasses
import datetime
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from appliance.base.errors import ConfigError, GangueError
from appliance.base.machine import VECTOR_FLAGS, vector_extensions
from appliance.base.paths import REPO_ROOT
from appliance.locator import LocateResult, registry
from appliance.locator.classical import ClassicalLocator
from lab.bench import report, stages
from lab.bench.methods import PRESETS, Method, available_methods, get_method, resolve_methods
from lab.bench.metrics import PairMetrics
from lab.bench.runner import BenchRun, run_bench
from simulator.datasets import Pair

CLASSICAL = ["orb-ransac", "orb-prosac", "akaze-ransac", "akaze-prosac", "sift-ransac", "sift-prosac"]


def gangue(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "appliance", *args], capture_output=True, text=True, timeout=300, cwd=REPO_ROOT
    )


def test_classical_presets() -> None:
    for name in CLASSICAL:
        detector, method = name.split("-")
        s = get_method(name).settings()
        assert (s.backend, s.classical.detector, s.geometry.method) == ("classical", detector, method)
    assert [m.name for m in resolve_methods(["orb-prosac,sift-ransac", "orb-prosac"])] == ["orb-prosac", "sift-ransac"]
    assert set(CLASSICAL) <= {m.name for m in resolve_methods(None)}


def test_the_second_opinion_presets() -> None:
    assert get_method("imssp").settings().imssp.second_opinion == "sift"  # the default
    assert get_method("imssp-nosecond").settings().imssp.second_opinion == ""
    # Rows comparing matchers show the networks alone; the MSRCR / RANSAC / Eq. 4 ablations vary the default.
    for name in ("imssp-lighterglue", "imssp-d4", "imssp-d3", "imssp-cascade", "imssp-belt-d4"):
        assert get_method(name).settings().imssp.second_opinion == "", name
    for name in ("imssp-nomsrcr", "imssp-ransac", "imssp-eq4"):
        assert get_method(name).settings().imssp.second_opinion == "sift", name
    with pytest.raises(ConfigError, match=r"imssp\.second_opinion"):
        Method("bad", "imssp", "", {"imssp": {"second_opinion": "surf"}}).settings()


def test_unknown_method_lists_the_valid_names() -> None:
    with pytest.raises(KeyError) as info:
        get_method("surf-prosac")
    message = str(info.value)
    assert "unknown bench method 'surf-prosac'" in message
    assert "valid methods: " in message and all(name in message for name in CLASSICAL)


def test_method_overrides_are_validated_like_a_config() -> None:
    with pytest.raises(ConfigError, match=r"classical\.detector"):
        Method("bad", "classical", "", {"classical": {"detector": "brisk"}}).settings()
    with pytest.raises(ConfigError, match="unknown key"):
        Method("bad", "classical", "", {"geometry": {"methd": "ransac"}}).settings()


@pytest.fixture
def extra_backend() -> Iterator[str]:
    name = "bench-test-backend"
    registry.register(name, ClassicalLocator)
    yield name
    registry._targets.pop(name, None)  # the registry has no unregister: tests only


def test_a_registered_backend_without_preset_joins_by_name(extra_backend: str) -> None:
    methods = available_methods()
    assert extra_backend in methods and extra_backend not in PRESETS
    assert methods[extra_backend].settings().backend == extra_backend
    assert "classical" not in methods  # classical has presets: it runs through them


@pytest.fixture(scope="module")
def orb_run() -> tuple[BenchRun, list[np.ndarray]]:
    """One in-process run of orb-prosac on GD-OT, 1 pair per level, for the module's tests to read (a test
    that changes it changes a copy), and the match picture its ``on_pair`` hook drew of the first pair."""
    pictures: list[np.ndarray] = []

    def hook(pair: Pair, method: Method, result: LocateResult, metrics: PairMetrics) -> None:
        if pair.scene.index == 0 and len(pictures) < 1:
            pictures.append(report.match_picture(pair, method.name, result, metrics))

    return run_bench([get_method("orb-prosac")], ["GD-OT"], 1, progress=False, on_pair=hook), pictures


def test_runner_and_report_in_process(orb_run: tuple[BenchRun, list[np.ndarray]], tmp_path: Path) -> None:
    run, pictures = orb_run
    assert len(run.records) == 4 and {r.level for r in run.records} == {"80cm", "70cm", "60cm", "50cm"}
    assert all(r.metrics.time_ms > 0 for r in run.records)
    text = report.format_report(run)
    for needle in ("### GD-OT", "80cm", "### Summary", "P %", "R %", "success %", "t p99 ms", "within 3 px"):
        assert needle in text
    meta = report.run_meta(run, "gangue bench test", datetime.datetime.now(datetime.UTC), [0.0])
    data = report.to_json(run, meta)
    json.dumps(data)
    assert data["summary"][0]["method"] == "orb-prosac" and data["thresholds"]["centre_mm"] == 5.0
    assert data["pr_curves"]["GD-OT"]["orb-prosac"]["recall"]
    md = report.markdown_results(text, meta, report.summary_table(run))
    assert report.summary_block(md) == report.summary_table(run)
    assert pictures and pictures[0].ndim == 3
    assert data["pair_times_ms"]["orb-prosac"]["locate"] == [round(r.metrics.time_ms, 2) for r in run.records]
    written = report.write_plots(data, tmp_path)
    assert [p.name for p in written] == ["pr_all.png", "pr_GD-OT.png", "latency.png"]
    assert all(p.stat().st_size > 0 for p in written)


def test_an_interrupted_run_resumes_from_its_checkpoint() -> None:
    class Killed(Exception):
        pass

    saved: list[BenchRun] = []

    def checkpoint(run: BenchRun) -> None:
        saved.append(copy.deepcopy(run))
        raise Killed  # the process dies right after its first checkpoint

    method = get_method("orb-prosac")
    with pytest.raises(Killed):
        run_bench([method], ["GD-OT"], 1, progress=False, checkpoint=checkpoint, checkpoint_every=2)
    partial = saved[0]
    assert [(r.level, r.index) for r in partial.records] == [("80cm", 0), ("70cm", 0)]
    done = run_bench([method], ["GD-OT"], 1, progress=False, resume=partial)
    assert [(r.level, r.index) for r in done.records] == [("80cm", 0), ("70cm", 0), ("60cm", 0), ("50cm", 0)]
    assert done.records[:2] == partial.records and done.elapsed_s > partial.elapsed_s
    with pytest.raises(GangueError, match="cannot resume"):
        run_bench([get_method("orb-ransac")], ["GD-OT"], 1, progress=False, resume=partial)


def test_bench_command_quick(tmp_path: Path) -> None:
    out = gangue(
        "bench",
        "--quick",
        "--methods",
        "orb-prosac",
        "--datasets",
        "GD-RT",
        "--quiet",
        "--json",
        str(tmp_path / "r.json"),
    )
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert (
        "Thresholds: match correct within 3 px; localized when the centre is within 5 mm and the angle within 2 deg"
        in text
    )
    assert "### GD-RT: rotation" in text and "### Summary" in text
    for level in ("-90deg", "-45deg", "0deg", "+45deg", "+90deg", "full"):
        assert f"| {level}" in text
    for column in ("P %", "R %", "success %", "err p50 mm", "err p95 mm", "t p50 ms", "t p95 ms", "t p99 ms"):
        assert column in text
    data = json.loads((tmp_path / "r.json").read_text())
    assert data["meta"]["pairs_per_level"] == 3 and data["meta"]["methods"] == ["orb-prosac"]
    assert len(data["levels"]) == 6
    # The stage speeds run after the matching and travel with the run's metadata.
    assert "### Stage speed" in text and "improved MSRCR" in text
    assert [(r["width"], r["height"], r["target_ms"]) for r in data["meta"]["stage_speed"]] == [
        (455, 360, 10.0),
        (640, 480, 25.0),
    ]


def test_stage_speeds_time_the_enhancement_on_the_benchmark_images() -> None:
    speeds = stages.measure_enhance(runs=5)
    assert [(s.width, s.height) for s in speeds] == [(455, 360), (640, 480)]
    for s in speeds:
        assert s.runs == 5 and 0 < s.p50_ms <= s.p99_ms
        assert s.met == (s.p50_ms <= s.target_ms)
    rows = stages.to_json(speeds)
    table = stages.format_table(rows)
    assert table.count("improved MSRCR") == 2 and "455 x 360" in table and "640 x 480" in table
    slow = dict(rows[0], p50_ms=99.0, met=False)
    assert "| NO |" in stages.format_table([slow])
    with pytest.raises(ValueError, match="runs must be at least 1"):
        stages.measure_enhance(runs=0)


def test_stage_region_stays_inside_the_image() -> None:
    img = np.arange(100 * 200).reshape(100, 200)
    r = stages._region(img, (195.0, 2.0), (64, 48))  # near a corner: shifted inside
    assert r.shape == (48, 64) and r[0, -1] == img[0, 199]
    with pytest.raises(ValueError, match="does not fit"):
        stages._region(img, (50.0, 50.0), (300, 48))


def test_bench_stages_only(tmp_path: Path) -> None:
    out = gangue("bench", "--stages-only", "--json", str(tmp_path / "s.json"))
    assert out.returncode == 0, out.stderr
    assert "improved MSRCR" in out.stdout and "### GD" not in out.stdout  # no matching benchmark
    data = json.loads((tmp_path / "s.json").read_text())
    assert len(data["stage_speed"]) == 2 and data["meta"]["machine"]["nproc"] >= 1
    # A new sorter's CPU: which vector extensions its kernels get is printed and recorded (it decides imssp's
    # speed more than the model name does).
    machine = data["meta"]["machine"]
    assert machine["vector_extensions"] == vector_extensions()
    assert f"machine: {machine['nproc']} cores (nproc), {machine['cpu']}, vector extensions: " in out.stdout


def test_bench_command_refuses_unknown_names() -> None:
    out = gangue("bench", "--quick", "--datasets", "GD-XX")
    assert out.returncode == 2
    assert "valid datasets: GD-OT, GD-ST, GD-RT, GD-CX" in out.stderr
    out = gangue("bench", "--quick", "--methods", "nope")
    assert out.returncode == 2 and "valid methods: orb-ransac" in out.stderr


def test_benchmark_doc_summary_matches_the_results_file() -> None:
    results = (REPO_ROOT / "docs" / "bench-results.md").read_text(encoding="utf-8")
    doc = (REPO_ROOT / "docs" / "benchmark.md").read_text(encoding="utf-8")
    table = report.summary_block(results)
    assert table.startswith("| method")
    assert report.summary_block(doc) == table  # regenerated by tools/update_doc_tables.py
    data = json.loads((REPO_ROOT / "docs" / "bench-results.json").read_text(encoding="utf-8"))
    # The page says how big the committed run is (the full size is 200 per level).
    per_level = data["meta"]["pairs_per_level"]
    assert f"{per_level} pairs per level" in doc
    assert [row["method"] for row in data["summary"]] == [line.split("|")[1].strip() for line in table.splitlines()[2:]]


def test_methods_differing_only_in_the_estimator_share_one_match_stage() -> None:
    from lab.bench.runner import open_methods, share_key

    methods = [get_method(n) for n in ("orb-ransac", "orb-prosac", "akaze-prosac", "imssp", "imssp-ransac")]
    opened, _ = open_methods(methods, strict=True)
    keys = {m.name: share_key(m, loc) for m, loc in opened}
    assert keys["orb-ransac"] == keys["orb-prosac"] != keys["akaze-prosac"]
    assert keys["imssp"] == keys["imssp-ransac"] != keys["orb-prosac"]
    assert share_key(get_method("imssp-nomsrcr"), opened[3][1]) != keys["imssp"]  # other settings: own stage
    # Shared or not, every method's accuracy is the same (only the timings differ).
    orb = methods[:2]
    shared = run_bench(orb, ["GD-OT"], 1, progress=False)
    alone = run_bench(orb, ["GD-OT"], 1, progress=False, share_matching=False)

    def accuracy(run: Any) -> list[Any]:
        return sorted(
            (r.method, r.level, r.metrics.found, r.metrics.final, r.metrics.tp, r.metrics.centre_error_mm)
            for r in run.records
        )

    assert accuracy(shared) == accuracy(alone) and len(shared.records) == 8


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """``gangue bench --pairs 2 --methods orb-prosac --datasets GD-OT --save-run run.json.gz``, run once for the
    module's tests of saved runs (they read the file, none changes it): the file and the command's output."""
    saved = tmp_path_factory.mktemp("saved") / "run.json.gz"
    out = gangue(
        "bench", "--pairs", "2", "--methods", "orb-prosac", "--datasets", "GD-OT", "--quiet", "--save-run", str(saved)
    )
    return saved, out


def test_saved_run_is_gzipped_json_and_loads_back(saved_run: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    import gzip

    saved, out = saved_run
    assert out.returncode == 0, out.stderr
    doc = json.loads(gzip.decompress(saved.read_bytes()))  # really gzip, really JSON
    assert (doc["format"], doc["version"], doc["partial"]) == ("gangue-bench-run", 1, False)
    # GD-OT's 4 levels, 2 pairs each.
    assert [m["name"] for m in doc["run"]["methods"]] == ["orb-prosac"] and len(doc["run"]["records"]) == 8
    again = gangue("bench", "--load-run", str(saved))
    assert again.returncode == 0, again.stderr
    assert "orb-prosac" in again.stdout and "### Summary" in again.stdout
    # The tables re-rendered from the file are the tables of the run.
    tables = out.stdout.split("### Summary")[1].split("(1 datasets")[0]
    assert again.stdout.split("### Summary")[1].split("(1 datasets")[0] == tables


def test_saved_run_round_trip_is_exact(orb_run: tuple[BenchRun, list[np.ndarray]], tmp_path: Path) -> None:
    """Every record, score and flag of a run comes back equal, NaN times and scores included."""
    import math

    from lab.bench.saved import read_run, write_run

    run = copy.deepcopy(orb_run[0])
    first = run.records[0]
    odd = np.asarray(first.scored.scores, dtype=np.float32).copy()
    if len(odd):
        odd[0] = np.nan
    run.records[0] = dataclasses.replace(
        first,
        metrics=dataclasses.replace(first.metrics, time_ms=math.nan),
        scored=dataclasses.replace(first.scored, scores=odd),
    )
    for name in ("run.json", "run.json.gz"):
        write_run(tmp_path / name, run, {"command": "test"}, partial=True)
        back = read_run(tmp_path / name)
        assert back.partial and back.meta == {"command": "test"}
        assert back.run.methods == run.methods and back.run.datasets == run.datasets
        assert (back.run.pairs_per_level, back.run.seed, back.run.errors) == (1, 0, run.errors)
        assert back.run.load_samples == run.load_samples and back.run.elapsed_s == run.elapsed_s
        assert len(back.run.records) == len(run.records)
        for a, b in zip(run.records, back.run.records, strict=True):
            assert (a.method, a.dataset, a.level, a.index, a.prepare_ms) == (
                b.method,
                b.dataset,
                b.level,
                b.index,
                b.prepare_ms,
            )
            ma, mb = dataclasses.asdict(a.metrics), dataclasses.asdict(b.metrics)
            ta, tb = ma.pop("time_ms"), mb.pop("time_ms")
            assert ta == tb or (math.isnan(ta) and math.isnan(tb))
            assert ma == mb
            assert b.scored.scores.dtype == np.float32
            np.testing.assert_array_equal(a.scored.scores, b.scored.scores)  # NaN equals NaN here
            np.testing.assert_array_equal(a.scored.correct, b.scored.correct)
            np.testing.assert_array_equal(a.scored.correct_on_target, b.scored.correct_on_target)
            assert a.scored.n_p == b.scored.n_p
        assert report.format_report(back.run) == report.format_report(run)


def test_bench_resume_continues_a_saved_checkpoint(orb_run: tuple[BenchRun, list[np.ndarray]], tmp_path: Path) -> None:
    from lab.bench.saved import read_run, write_run

    run = copy.deepcopy(orb_run[0])
    run.records = run.records[:2]  # a checkpoint: two of the four pairs done
    meta = report.run_meta(run, "gangue bench first", datetime.datetime.now(datetime.UTC), [0.0])
    checkpoint = tmp_path / "run.json.gz"
    write_run(checkpoint, run, meta, partial=True)
    args = ("bench", "--pairs", "1", "--datasets", "GD-OT", "--quiet", "--no-stage-speed")
    out = gangue(*args, "--save-run", str(checkpoint), "--resume")
    assert out.returncode == 0, out.stderr[-2000:]
    done = read_run(checkpoint)
    assert not done.partial and [m.name for m in done.run.methods] == ["orb-prosac"]
    assert [r.level for r in done.run.records] == ["80cm", "70cm", "60cm", "50cm"]
    assert [r.metrics for r in done.run.records[:2]] == [r.metrics for r in run.records]  # kept, not re-run
    assert done.meta["command"] == "gangue bench first" and len(done.meta["resumed_by"]) == 1
    again = gangue(*args, "--save-run", str(checkpoint), "--resume")
    assert again.returncode == 2 and "that run is complete" in again.stderr


def test_saved_runs_of_another_kind_are_refused(tmp_path: Path) -> None:
    import gzip
    import pickle

    from lab.bench.saved import read_run

    pickled = tmp_path / "old.pkl.gz"
    pickled.write_bytes(gzip.compress(pickle.dumps({"run": None, "meta": {}})))
    with pytest.raises(GangueError, match="a pickled bench run; saved runs are JSON now and pickles are not loaded"):
        read_run(pickled)
    other = tmp_path / "other.json"
    other.write_text('{"format": "something else"}')
    with pytest.raises(GangueError, match="not a saved bench run"):
        read_run(other)
    later = tmp_path / "later.json"
    later.write_text('{"format": "gangue-bench-run", "version": 99}')
    with pytest.raises(GangueError, match="format version 99"):
        read_run(later)
    out = gangue("bench", "--load-run", str(pickled))
    assert out.returncode == 2 and "pickles are not loaded" in out.stderr and "Traceback" not in out.stderr


def test_compare_reports_each_level_and_the_changed_pairs(
    saved_run: tuple[Path, subprocess.CompletedProcess[str]], tmp_path: Path
) -> None:
    """gangue bench --compare: two saved runs of the same pairs, level by level; a pair whose outcome differs is
    listed. The second run is the first with one pair's result taken away (not found, no final matches)."""
    from lab.bench.saved import read_run, write_run

    before, out = saved_run
    assert out.returncode == 0, out.stderr
    saved = read_run(before)
    run = saved.run
    first = next(i for i, r in enumerate(run.records) if r.metrics.found)
    lost = run.records[first]
    run.records[first] = dataclasses.replace(
        lost,
        metrics=dataclasses.replace(lost.metrics, found=False, reason="few_inliers", final=0, tp=0, tp_on_target=0),
    )
    after = tmp_path / "after.json"
    write_run(after, run, saved.meta, partial=False)
    got = gangue("bench", "--compare", str(before), str(after))
    assert got.returncode == 0, got.stderr[-2000:]
    assert "orb-prosac: 8 pairs in both (8 / 8 in each)" in got.stdout
    rows = [line for line in got.stdout.splitlines() if line.startswith("| GD-OT")]
    assert [r.split("|")[2].strip() for r in rows] == ["80cm", "70cm", "60cm", "50cm"]
    changed = next(r for r in rows if r.split("|")[2].strip() == lost.level)
    found_after = sum(r.metrics.found for r in run.records if r.level == lost.level)
    assert f"{found_after + 1} -> {found_after}" in changed
    assert f"GD-OT {lost.level} pair {lost.index}: found True -> False (None -> few_inliers)" in got.stdout
    assert "1 of 8 pairs changed found / localized" in got.stdout
    wrong = gangue("bench", "--compare", str(before), str(after), "--methods", "sift")
    assert wrong.returncode == 2 and "no pairs of method 'sift'" in wrong.stderr


def test_variants_run_settings_side_by_side(tmp_path: Path) -> None:
    """gangue bench --variant NAME=JSON: named settings overrides benchmarked like methods, each with its stage
    timings; a bad variant is refused; a saved run of variants re-renders without them on the command line."""
    orb = '{"backend": "classical", "classical": {"detector": "orb"}}'
    few = '{"backend": "classical", "classical": {"detector": "orb", "max_features": 16}}'
    saved = tmp_path / "variants.json"
    out = gangue(
        "bench", "--variant", f"orb={orb}", "--variant", f"orb16={few}", "--pairs", "1", "--datasets", "GD-ST",
        "--quiet", "--no-stage-speed", "--save-run", str(saved),
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    summary = out.stdout.split("### Summary")[1]
    rows = {line.split("|")[1].strip(): line for line in summary.splitlines() if line.startswith("| orb")}
    assert set(rows) == {"orb", "orb16"}
    assert all("|     4 |" in row for row in rows.values())  # 4 GD-ST levels x 1 pair
    levels = [line.split("|")[1:3] for line in out.stdout.split("### Summary")[0].splitlines() if "alpha |" in line]
    assert [(lv.strip(), m.strip()) for lv, m in levels] == [
        (lv, m) for lv in ("0.3alpha", "0.5alpha", "0.7alpha", "0.9alpha") for m in ("orb", "orb16")
    ]
    assert "orb16: prepare" in out.stdout and "total" in out.stdout
    again = gangue("bench", "--load-run", str(saved))
    assert again.returncode == 0 and "| orb16 " in again.stdout
    bad = gangue("bench", "--variant", "x={")
    assert bad.returncode == 2 and "variant x: bad JSON" in bad.stderr
    clash = gangue("bench", "--methods", "orb-prosac", "--variant", "orb-prosac={}")
    assert clash.returncode == 2 and "a method of that name is benchmarked already" in clash.stderr


def test_vector_extensions_read_from_cpuinfo() -> None:
    """x86 ``flags`` and Arm ``Features`` lines, in VECTOR_FLAGS order; the first CPU's line only; none: empty."""
    x86 = (
        "processor\t: 0\nmodel name\t: AMD EPYC\n"
        "flags\t\t: fpu sse4_2 avx2 fma avx avx512f avx512bw avx512vl avx512_vnni avx_vnni avx512_bf16\n"
        "processor\t: 1\nflags\t\t: fpu sse4_2\n"
    )
    assert vector_extensions(x86) == [
        "sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "avx512_bf16", "avx_vnni"
    ]  # fmt: skip
    assert vector_extensions("processor\t: 0\nflags\t\t: fpu sse4_2 avx avx2 fma f16c\n") == [
        "sse4_2", "avx", "avx2", "fma", "f16c"
    ]  # fmt: skip
    arm = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp sve i8mm bf16\nCPU implementer\t: 0x41\n"
    assert vector_extensions(arm) == ["asimd", "asimddp", "sve", "i8mm", "bf16"]
    assert vector_extensions("processor\t: 0\nvendor_id\t: Unknown\n") == []
    here = Path("/proc/cpuinfo")
    if here.is_file():  # this machine: the same answer as reading the file by hand
        flags = next(ln for ln in here.read_text().splitlines() if ln.startswith(("flags", "Features")))
        have = set(flags.split(":", 1)[1].split())
        assert vector_extensions() == [f for f in VECTOR_FLAGS if f in have]
