"""appliance.spool: what no pair takes (an image whose JSON never comes, names that are not <id>.png /
<id>.json, directories, FIFOs, links) goes to failed/ with a reason once it has stood unchanged for
spool.orphan_after_s; before that, and for a writer still at work, it is left alone. Real files in tmp_path;
the spool's clock is the ``now`` each poll is given."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
from spool_hostile_cases import good_png
from spool_support import CLASSES, WAIT_S, doc

from appliance.service.pipeline import failure_kind
from appliance.spool import SpoolDirectory, SpoolFailure, SpoolSettings

GRACE_S = 60.0


@pytest.fixture(scope="module")
def png() -> bytes:
    return good_png()


@pytest.fixture()
def spool(tmp_path: Path) -> SpoolDirectory:
    return SpoolDirectory(SpoolSettings(directory=tmp_path / "spool", orphan_after_s=GRACE_S), CLASSES)


def entries(directory: Path) -> set[str]:
    return set(os.listdir(directory))


def inbox(spool: SpoolDirectory) -> set[str]:
    return entries(spool.root) - {"claimed", "done", "failed"}


def reason(spool: SpoolDirectory, stem: str) -> str:
    return (spool.root / "failed" / f"{stem}.reason").read_text(encoding="utf-8").splitlines()[0]


def poll(spool: SpoolDirectory, now: float) -> tuple[list[str], list[SpoolFailure]]:
    t0 = time.monotonic()
    targets, failures = spool.poll(now=now, wait_s=WAIT_S)
    assert time.monotonic() - t0 < WAIT_S  # never blocks on what it finds (a FIFO is never opened)
    return [t.target_id for t in targets], failures


def test_image_without_its_json_goes_to_failed_once_older_than_the_grace(spool: SpoolDirectory, png: bytes) -> None:
    (spool.root / "lone.png").write_bytes(png)
    assert poll(spool, 100.0) == ([], [])  # first seen
    assert poll(spool, 100.0 + GRACE_S - 0.1) == ([], [])
    assert inbox(spool) == {"lone.png"}

    targets, failures = poll(spool, 100.0 + GRACE_S)
    assert targets == []
    assert [(f.target_id, f.reason) for f in failures] == [
        ("lone", "image without its JSON for 60 s (lone.json never came)")
    ]
    assert failure_kind(failures[0].reason) == "bad_input"  # the service counts it as a refused input
    assert inbox(spool) == set()
    assert entries(spool.root / "failed") == {"lone.png", "lone.reason"}
    assert (spool.root / "failed" / "lone.png").read_bytes() == png  # moved as it was, nothing lost
    assert reason(spool, "lone") == failures[0].reason
    assert entries(spool.root / "claimed") == entries(spool.root / "done") == set()


def test_a_fresh_image_without_its_json_is_left_alone(spool: SpoolDirectory, png: bytes) -> None:
    (spool.root / "early.png").write_bytes(png)
    for now in (0.0, 1.0, 30.0, GRACE_S - 0.1):
        assert poll(spool, now) == ([], [])
    assert inbox(spool) == {"early.png"}
    assert entries(spool.root / "failed") == set()


def test_an_image_whose_json_comes_within_the_grace_is_processed_normally(spool: SpoolDirectory, png: bytes) -> None:
    (spool.root / "slow.png").write_bytes(png)
    assert poll(spool, 0.0) == ([], [])
    assert poll(spool, 40.0) == ([], [])
    (spool.root / "slow.json").write_text(json.dumps(doc("slow")), encoding="utf-8")
    assert poll(spool, GRACE_S - 1.0) == (["slow"], [])
    spool.finish("slow", ok=True)
    assert poll(spool, 10 * GRACE_S) == ([], [])  # its clock ended with the claim
    assert entries(spool.root / "done") == {"slow.png", "slow.json"}
    assert entries(spool.root / "failed") == set()


def test_a_file_still_being_written_starts_its_clock_again(spool: SpoolDirectory, png: bytes) -> None:
    temp = spool.root / ".big.png.part"  # a writer's temporary name, growing
    temp.write_bytes(png[:100])
    assert poll(spool, 0.0) == ([], [])
    with temp.open("ab") as f:
        f.write(png[100:200])
    assert poll(spool, GRACE_S) == ([], [])  # changed since first seen: not old
    assert poll(spool, 2 * GRACE_S - 0.1) == ([], [])
    assert inbox(spool) == {".big.png.part"}
    _, failures = poll(spool, 2 * GRACE_S)
    assert [f.reason for f in failures] == [
        "not a spool file name: '.big.png.part' (a temporary name left unchanged for 60 s)"
    ]
    assert entries(spool.root / "failed") == {"big.png.part.junk", "big.png.part.reason"}


@pytest.mark.parametrize(
    ("name", "stem", "expected"),
    [
        ("notes.txt", "notes.txt", "not a spool file name: 'notes.txt' (the spool takes <id>.png and <id>.json only)"),
        ("t1.PNG", "t1.PNG", "not a spool file name: 't1.PNG' (the spool takes <id>.png and <id>.json only)"),
        ("t2.jpg", "t2.jpg", "not a spool file name: 't2.jpg' (the spool takes <id>.png and <id>.json only)"),
        ("t3.reason", "t3.reason", "not a spool file name: 't3.reason' (the spool takes <id>.png and <id>.json only)"),
        ("README", "README", "not a spool file name: 'README' (the spool takes <id>.png and <id>.json only)"),
        ("bad id!.png", "bad_id_.png",
         "not a spool file name: 'bad id!.png' (an <id> is 1-64 characters of A-Z a-z 0-9 . _ -)"),
        ("-dash.png", "-dash.png",
         "not a spool file name: '-dash.png' (an <id> is 1-64 characters of A-Z a-z 0-9 . _ -)"),
        ("x" * 65 + ".png", "x" * 64,
         f"not a spool file name: {'x' * 65 + '.png'!r:.57}... (an <id> is 1-64 characters of A-Z a-z 0-9 . _ -)"),
        ("line\nforged.txt", "line_forged.txt",
         "not a spool file name: 'line\\nforged.txt' (the spool takes <id>.png and <id>.json only)"),
        (os.fsdecode(b"\xff\xfe.bin"), "__.bin",
         "not a spool file name: '\\udcff\\udcfe.bin' (the spool takes <id>.png and <id>.json only)"),
    ],
)  # fmt: skip
def test_a_name_that_is_not_a_spool_file_goes_to_failed_under_a_safe_name(
    spool: SpoolDirectory, png: bytes, name: str, stem: str, expected: str
) -> None:
    (spool.root / name).write_bytes(png)
    assert poll(spool, 0.0) == ([], [])
    assert inbox(spool) == {name}
    _, failures = poll(spool, GRACE_S)
    assert [(f.target_id, f.reason) for f in failures] == [(name, expected)]
    assert "\n" not in failures[0].reason
    assert inbox(spool) == set()
    assert entries(spool.root / "failed") == {f"{stem}.junk", f"{stem}.reason"}
    assert (spool.root / "failed" / f"{stem}.junk").read_bytes() == png
    assert reason(spool, stem) == expected


def test_a_directory_a_fifo_and_links_are_moved_unopened_and_never_block(
    spool: SpoolDirectory, tmp_path: Path, png: bytes
) -> None:
    root = spool.root
    (root / "a dir").mkdir()
    (root / "a dir" / "inside.png").write_bytes(png)
    os.mkfifo(root / "pipe")  # opened for reading without O_NONBLOCK, it would block the poll for ever
    os.mkfifo(root / "fifo.png")  # an <id>.png without JSON that is a FIFO
    (root / "dangling.png").symlink_to(tmp_path / "nowhere.png")
    outside = tmp_path / "outside.txt"
    outside.write_text("not the spool's", encoding="utf-8")
    (root / "link").symlink_to(outside)
    assert poll(spool, 0.0) == ([], [])
    assert inbox(spool) == {"a dir", "pipe", "fifo.png", "dangling.png", "link"}

    _, failures = poll(spool, GRACE_S)
    got = {f.target_id: f.reason for f in failures}
    shop = "the spool takes <id>.png and <id>.json only"
    assert got == {
        "a dir": f"not a spool file name: 'a dir' ({shop}, a directory)",
        "pipe": f"not a spool file name: 'pipe' ({shop}, a FIFO)",
        "fifo": "image without its JSON for 60 s (fifo.json never came, a FIFO)",
        "dangling": "image without its JSON for 60 s (dangling.json never came, a symbolic link)",
        "link": f"not a spool file name: 'link' ({shop}, a symbolic link)",
    }
    failed = root / "failed"
    assert inbox(spool) == set()
    assert (failed / "a_dir.junk" / "inside.png").read_bytes() == png  # moved whole
    assert (failed / "fifo.png").is_fifo() and (failed / "pipe.junk").is_fifo()
    assert os.readlink(failed / "dangling.png") == str(tmp_path / "nowhere.png")  # the link itself moved
    assert os.readlink(failed / "link.junk") == str(outside)
    assert outside.read_text(encoding="utf-8") == "not the spool's"  # the target of a link is never touched


def test_a_stray_file_beside_pairs_leaves_them_alone(spool: SpoolDirectory, png: bytes) -> None:
    root = spool.root
    (root / "junk.tmp").write_bytes(b"x")
    assert poll(spool, 0.0) == ([], [])
    for tid in ("p1", "p2"):
        (root / f"{tid}.png").write_bytes(png)
        (root / f"{tid}.json").write_text(json.dumps(doc(tid)), encoding="utf-8")
    (root / "waiting.json").write_text(json.dumps(doc("waiting")), encoding="utf-8")  # its image comes later
    targets, failures = poll(spool, GRACE_S)
    assert sorted(targets) == ["p1", "p2"]
    assert [f.target_id for f in failures] == ["junk.tmp"]
    assert inbox(spool) == {"waiting.json"}  # a JSON is the claim's to judge (spool.image_wait_s)


def test_strays_go_a_few_per_poll(spool: SpoolDirectory) -> None:
    count = 3 * spool.settings.max_claims_per_poll + 1
    for i in range(count):
        (spool.root / f"junk{i:03d}.txt").write_bytes(b"x")
    assert poll(spool, 0.0) == ([], [])
    moved = [len(poll(spool, GRACE_S + step)[1]) for step in range(5)]
    assert moved == [8, 8, 8, 1, 0]
    assert inbox(spool) == set()
    assert len(entries(spool.root / "failed")) == 2 * count


def test_the_spool_own_directories_and_lost_found_are_never_taken(spool: SpoolDirectory) -> None:
    (spool.root / "lost+found").mkdir()
    for now in (0.0, GRACE_S, 10 * GRACE_S):
        assert poll(spool, now) == ([], [])
    assert entries(spool.root) == {"claimed", "done", "failed", "lost+found"}


def test_a_stray_of_the_same_name_as_an_earlier_outcome_gets_a_suffix(spool: SpoolDirectory, png: bytes) -> None:
    for now in (0.0, GRACE_S):
        (spool.root / "again.png").write_bytes(png)
        (spool.root / "again.txt").write_bytes(png)
        poll(spool, now)
        poll(spool, now + GRACE_S)
    assert entries(spool.root / "failed") == {
        "again.png", "again.reason", "again.1.png", "again.1.reason",
        "again.txt.junk", "again.txt.reason", "again.txt.1.junk", "again.txt.1.reason",
    }  # fmt: skip


def test_retention_deletes_a_refused_directory_with_what_it_holds(spool: SpoolDirectory, png: bytes) -> None:
    (spool.root / "old dir").mkdir()
    (spool.root / "old dir" / "x.png").write_bytes(png)
    poll(spool, 0.0)
    poll(spool, GRACE_S)
    failed = spool.root / "failed"
    assert entries(failed) == {"old_dir.junk", "old_dir.reason"}
    month_ago = time.time() - 2 * spool.settings.failed_max_age_days * 86400
    for name in entries(failed):
        os.utime(failed / name, (month_ago, month_ago), follow_symlinks=False)
    result = spool.prune()
    assert entries(failed) == set()
    assert result.removed == 2 and spool.write_errors == 0
