"""Two runs, or a run and an undo, racing on one database in real processes: no undo record
and no edit is ever lost, and a live run's pending record is never settled by another."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import time

import pytest
from helpers.synthetic import row_hashes

from xdg_filter.colmap.edit import undo_log_path
from xdg_filter.errors import ExitCode

pytestmark = pytest.mark.slow  # real processes that wait for each other (10-30 s each)


def start(*args, pause: str | None = None) -> subprocess.Popen:
    env = {**os.environ, **({"XDG_FILTER_PAUSE": pause} if pause else {})}
    return subprocess.Popen(
        [sys.executable, "-m", "xdg_filter", *map(str, args), "--json", "-q"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def runs(database):
    conn = sqlite3.connect(undo_log_path(database))
    try:
        return conn.execute("SELECT run_id, state FROM runs ORDER BY run_id").fetchall()
    finally:
        conn.close()


def wait_for_pending(database, timeout=60.0) -> int:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if undo_log_path(database).exists():
            pending = [r for r, state in runs(database) if state == "pending"]
            if pending:
                return pending[0]
        time.sleep(0.05)
    raise AssertionError("no pending run appeared")


def scores_removing(scores_file, path, removed: set[int]):
    """A score file giving p = 0.1 to the candidate lines numbered in ``removed``."""
    lines = scores_file.read_text().splitlines()
    rows = [line.split("\t") for line in lines[1:]]
    out = [lines[0]] + [
        f"{r[0]}\t{r[1]}\t{0.1 if k in removed else 0.95}" for k, r in enumerate(rows)
    ]
    path.write_text("\n".join(out) + "\n")
    return path


def test_an_undo_never_settles_a_live_runs_pending_record(synthetic, scores_file, tmp_path):
    db = synthetic.database
    assert subprocess.run([sys.executable, "-m", "xdg_filter", db, "--scores", scores_file,
                           "-q"]).returncode == 0  # fmt: skip
    # A second run, on other pairs, stands between logging its run and editing.
    second = scores_removing(scores_file, tmp_path / "second.tsv", {0, 1})
    runner = start(db, "--scores", second, pause="after-undo-log:20")
    live = wait_for_pending(db)
    undo = subprocess.run(
        [sys.executable, "-m", "xdg_filter", db, "--undo", "--json", "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert undo.returncode == 0, undo.stderr
    assert json.loads(undo.stdout)["undone_run"] == 1
    assert (live, "pending") in runs(db)  # left alone: its owner is alive
    out, err = runner.communicate(timeout=180)
    assert runner.returncode == 0, err
    assert runs(db) == [(1, "undone"), (live, "applied")]
    assert json.loads(out)["edit"]["run_id"] == live


def test_a_run_racing_another_on_the_same_pairs_edits_nothing_and_loses_no_record(
    synthetic, scores_file, tmp_path
):
    db = synthetic.database
    before = row_hashes(db)
    slow = start(db, "--scores", scores_file, pause="after-undo-log:10")
    slow_run = wait_for_pending(db)
    fast = subprocess.run(
        [sys.executable, "-m", "xdg_filter", db, "--scores", scores_file, "--json", "-q"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert fast.returncode == 0, fast.stderr
    fast_run = json.loads(fast.stdout)["edit"]["run_id"]
    _, err = slow.communicate(timeout=180)
    assert slow.returncode == ExitCode.DATABASE_CHANGED, err
    assert "changed while the filter was running" in err and "nothing was edited" in err
    assert fast_run != slow_run and runs(db) == [(fast_run, "applied")]
    assert subprocess.run([sys.executable, "-m", "xdg_filter", db, "--undo", "-q"]).returncode == 0
    assert row_hashes(db) == before


def test_two_runs_on_disjoint_pairs_racing_both_keep_their_records(
    synthetic, scores_file, tmp_path
):
    db = synthetic.database
    before = row_hashes(db)
    a = start(db, "--scores", scores_removing(scores_file, tmp_path / "a.tsv", {0}),
              pause="after-undo-log:10")  # fmt: skip
    wait_for_pending(db)
    b = subprocess.run(
        [sys.executable, "-m", "xdg_filter", db, "--json", "-q", "--scores",
         scores_removing(scores_file, tmp_path / "b.tsv", {1})],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    out_a, err_a = a.communicate(timeout=180)
    assert a.returncode == 0 and b.returncode == 0, (err_a, b.stderr)
    run_a, run_b = json.loads(out_a)["edit"]["run_id"], json.loads(b.stdout)["edit"]["run_id"]
    assert run_a != run_b
    assert sorted(runs(db)) == sorted([(run_a, "applied"), (run_b, "applied")])
    for _ in range(2):
        undo = subprocess.run([sys.executable, "-m", "xdg_filter", db, "--undo", "-q"])
        assert undo.returncode == 0
    assert row_hashes(db) == before


def test_run_ids_are_never_reused(synthetic, scores_file):
    db = synthetic.database
    ids = []
    for _ in range(3):
        run = subprocess.run(
            [sys.executable, "-m", "xdg_filter", db, "--scores", scores_file, "--json", "-q"],
            capture_output=True, text=True,
        )  # fmt: skip
        ids.append(json.loads(run.stdout)["edit"]["run_id"])
        assert (
            subprocess.run([sys.executable, "-m", "xdg_filter", db, "--undo", "-q"]).returncode == 0
        )
        # Drop the undone run from the log by hand, as if it had never been written.
        conn = sqlite3.connect(undo_log_path(db))
        conn.execute("DELETE FROM runs WHERE run_id = ?", (ids[-1],))
        conn.commit()
        conn.close()
    assert ids == sorted(set(ids))


CHILD = """
import json, sys
from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.colmap.edit import apply_edit
injected = {frozenset(p) for p in json.loads(sys.argv[2])}
with ColmapDatabase.open(sys.argv[1], writable=True) as db:
    removed = [c for c in db.list_pairs().candidates
               if frozenset((c.name1, c.name2)) in injected]
    apply_edit(db, removed, {p.pair_id: 0.1 for p in removed})
"""


def test_a_hundred_kills_at_random_moments_never_leave_a_half_edit_or_a_lost_record(
    synthetic, tmp_path
):
    import random
    import shutil

    from xdg_filter.colmap.database import ColmapDatabase
    from xdg_filter.colmap.edit import undo_latest

    before = row_hashes(synthetic.database)
    pairs = json.dumps([list(p) for p in synthetic.injected])
    work = tmp_path / "work.db"

    def child():
        return subprocess.Popen([sys.executable, "-c", CHILD, str(work), pairs])

    shutil.copy(synthetic.database, work)
    clock = time.perf_counter()
    assert child().wait() == 0
    lifetime = time.perf_counter() - clock
    after = row_hashes(work)
    assert after != before
    rng = random.Random(0)
    outcomes = {"before": 0, "after": 0}
    for _ in range(100):
        for path in tmp_path.glob("work.db*"):
            path.unlink()
        shutil.copy(synthetic.database, work)
        proc = child()
        time.sleep(rng.uniform(0.3, 1.1) * lifetime)
        proc.kill()
        proc.wait()
        state = row_hashes(work)
        assert state in (before, after)  # all pairs or none
        outcomes["before" if state == before else "after"] += 1
        with ColmapDatabase.open(work, writable=True) as db:
            if state == after:  # the edit committed: its record must be there to undo it
                assert undo_latest(db).pairs == len(synthetic.injected)
        assert row_hashes(work) == before
    assert outcomes["before"] and outcomes["after"], outcomes  # both sides were hit
