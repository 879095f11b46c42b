"""Generated hostile inputs: malformed score files, corrupted databases, odd output paths.

For each, the run ends with a documented exit code (never 1, never a traceback) and the
database and its undo log are unchanged unless the run was meant to edit and succeeded.
"""

from __future__ import annotations

import hashlib
import shutil
import sqlite3
import tempfile
from pathlib import Path

import pytest
from click.testing import CliRunner
from helpers.synthetic import build_synthetic_doppelgangers, known_answer_scores, lengthen_names
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from xdg_filter.cli import main
from xdg_filter.colmap.edit import undo_log_path
from xdg_filter.errors import ExitCode

DOCUMENTED = {int(code) for code in ExitCode} - {ExitCode.INTERNAL}
SETTINGS = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    folder = tmp_path_factory.mktemp("hostile")
    scene = build_synthetic_doppelgangers(folder / "scene")
    scores = known_answer_scores(scene, folder / "scores.tsv")
    return scene.database, scores


def digest(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.exists() else None


def run_cli(*args) -> tuple[int, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError(f"traceback for {args}: {result.exception!r}") from result.exception
    assert result.exit_code in DOCUMENTED, (args, result.exit_code, result.stderr)
    assert "Traceback" not in result.stderr
    return result.exit_code, result.stderr


class Workspace:
    """A fresh copy of the base database (and nothing else) per example."""

    def __init__(self, base):
        self.folder = Path(tempfile.mkdtemp(prefix="xdg-hostile-"))
        self.database = self.folder / "database.db"
        shutil.copy(base[0], self.database)
        self.scores = base[1]

    def snapshot(self):
        return digest(self.database), digest(undo_log_path(self.database))

    def close(self):
        shutil.rmtree(self.folder, ignore_errors=True)


score_line = st.one_of(
    st.text(max_size=80),
    st.builds(
        lambda a, b, p: f"{a}\t{b}\t{p}",
        st.sampled_from(["A_camera000001_frame000000.png", "B_camera000001_frame000001.png", "x"]),
        st.sampled_from(["A_camera000001_frame000001.png", "B_camera000001_frame000000.png", ""]),
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8)),
    ),
)


@SETTINGS
@given(
    content=st.one_of(
        st.binary(max_size=400),
        st.lists(score_line, max_size=12).map(lambda lines: "\n".join(lines).encode()),
        st.lists(score_line, max_size=12).map(lambda ls: "\n".join(ls).encode("utf-16")),
    )
)
def test_malformed_score_files_give_a_documented_code_and_change_nothing(base, content):
    space = Workspace(base)
    try:
        scores = space.folder / "hostile.tsv"
        scores.write_bytes(content)
        before = space.snapshot()
        code, _ = run_cli(space.database, "--scores", scores)
        if code != 0:
            assert space.snapshot() == before
    finally:
        space.close()


SQL_CORRUPTIONS = [
    "UPDATE keypoints SET data = ? WHERE image_id = 1",
    "UPDATE two_view_geometries SET data = ? WHERE pair_id = "
    "(SELECT max(pair_id) FROM two_view_geometries WHERE rows > 0)",
    "UPDATE two_view_geometries SET rows = 'many' WHERE pair_id = "
    "(SELECT max(pair_id) FROM two_view_geometries WHERE rows > 0) AND ? IS NOT NULL",
    "UPDATE images SET name = ? WHERE image_id = 2",
    # Another tool's images table, without COLMAP's UNIQUE name, holding a duplicate.
    "SCRIPT: CREATE TABLE images2 AS SELECT * FROM images; DROP TABLE images; "
    "ALTER TABLE images2 RENAME TO images; "
    "UPDATE images SET name = (SELECT name FROM images WHERE image_id = 1) WHERE image_id = 2;",
    "SCRIPT: CREATE TRIGGER sneaky AFTER UPDATE ON two_view_geometries "
    "BEGIN DELETE FROM images; END;",
    "UPDATE images SET name = '../../etc/' || name WHERE ? IS NOT NULL",
    "UPDATE cameras SET params = ? WHERE camera_id = 1",
    "DELETE FROM images WHERE image_id = 3 AND ? IS NOT NULL",
    # A row header the mapper trusts: 10^9 keypoints (it allocated 24 GiB and was killed).
    "UPDATE keypoints SET rows = 1000000000 WHERE image_id = 2 AND ? IS NOT NULL",
]

corruption = st.one_of(
    st.tuples(st.just("flip"), st.integers(100, 10**6), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(b"")),
    st.tuples(
        st.just("sql"),
        st.integers(0, len(SQL_CORRUPTIONS) - 1),
        st.sampled_from([b"", b"\x00" * 7, b"\xff" * 48, "é".encode()]),
    ),
)


def corrupt(database: Path, kind: str, where: int, data: bytes) -> None:
    if kind == "flip":
        blob = bytearray(database.read_bytes())
        offset = where % max(len(blob) - len(data), 1)
        blob[offset : offset + len(data)] = data
        database.write_bytes(bytes(blob))
    elif kind == "truncate":
        blob = database.read_bytes()
        database.write_bytes(blob[: where % len(blob)])
    else:
        statement = SQL_CORRUPTIONS[where]
        conn = sqlite3.connect(database)
        if statement.startswith("SCRIPT:"):
            conn.executescript(statement.removeprefix("SCRIPT:"))
        else:
            conn.execute(statement, (data,))
        conn.commit()
        conn.close()


@SETTINGS
# "conflict" maps a copy of the corrupted database with pycolmap: the weight-free default.
@given(
    case=corruption, scorer=st.sampled_from(["file", "geometric", "conflict"]), dry=st.booleans()
)
def test_corrupted_databases_give_a_documented_code_and_change_nothing(base, case, scorer, dry):
    space = Workspace(base)
    try:
        corrupt(space.database, *case)
        before = space.snapshot()
        args = ["--scores", space.scores] if scorer == "file" else ["--scorer", scorer]
        code, _ = run_cli(space.database, *args, "--images", space.folder,
                          *(["--dry-run"] if dry else []))  # fmt: skip
        if code != 0 or dry:
            assert space.snapshot() == before
        # Undo of whatever happened must be clean too.
        undo_code, _ = run_cli(space.database, "--undo")
        assert undo_code in (ExitCode.OK, ExitCode.UNDO, ExitCode.NOT_SQLITE, ExitCode.NOT_COLMAP,
                             ExitCode.DATABASE_MISSING)  # fmt: skip
    finally:
        space.close()


@pytest.mark.parametrize("scorer", ["file", "conflict"])
def test_a_database_the_mapper_would_choke_on_is_refused_before_any_edit(base, scorer, tmp_path):
    """--then-map (and the conflict scorer's own mapping) check the rows pycolmap trusts
    before scoring: exit 5 naming the row, nothing edited, no undo log."""
    space = Workspace(base)
    try:
        corrupt(space.database, "sql", len(SQL_CORRUPTIONS) - 1, b"")
        before = space.snapshot()
        args = ["--scores", space.scores] if scorer == "file" else ["--scorer", scorer]
        code, stderr = run_cli(space.database, *args, "--then-map", "--output", tmp_path / "m")
        assert code == ExitCode.NOT_COLMAP
        assert "the keypoints of image 2 are corrupt" in stderr
        assert space.snapshot() == before and not undo_log_path(space.database).exists()
    finally:
        space.close()


@pytest.mark.parametrize("case", ["camera smaller than its images", "names past int()"])
def test_rows_pycolmap_maps_but_that_are_odd_are_scored_by_the_conflict_scorer(base, case):
    """Found by a hostile-input audit (session 19), both exit 1 before: a camera whose width and
    height are half its images' (its keypoints lie outside its frame: one camera shared by
    images of several sizes), and image names whose digits int() refuses (a circled digit,
    which str.isdigit() accepts, and a run of 4,400 digits). Scored, nothing edited (a dry
    run), the first said in a warning."""
    space = Workspace(base)
    try:
        if case == "camera smaller than its images":
            with sqlite3.connect(space.database) as db:
                db.execute("UPDATE cameras SET width = width / 2, height = height / 2")
            db.close()
        else:
            lengthen_names(space.database, 4400, mark="\u2460")
        before = space.snapshot()
        code, stderr = run_cli(space.database, "--scorer", "conflict", "--dry-run")
        assert code == 0, stderr
        assert space.snapshot() == before
        warned = "outside their camera's width x height" in stderr
        assert warned == (case == "camera smaller than its images")
    finally:
        space.close()


odd_path = st.sampled_from(
    [
        "{db}",
        "{db}-wal",
        "{db}-journal",
        "{db}.xdg-undo.sqlite",
        "{db}.xdg-undo.lock",
        "{db}.xdg-scores.sqlite",
        "{folder}/link-to-db",
        "{folder}/sub/../database.db",
        "{folder}/missing/out.tsv",
        "{folder}",
        "{folder}/fifo",
        "/dev/null",
        "{folder}/ok.tsv",
        "{folder}/graph.bmp",
    ]
)


@SETTINGS
@given(
    option=st.sampled_from(["--scores-out", "--graph-png", "--pairs-out", "--output"]),
    template=odd_path,
    dry=st.booleans(),
)
def test_odd_output_paths_never_overwrite_the_database_or_the_undo_log(base, option, template, dry):
    import os

    space = Workspace(base)
    try:
        (space.folder / "sub").mkdir()
        (space.folder / "link-to-db").symlink_to(space.database)
        os.mkfifo(space.folder / "fifo")
        # A first run, so that an undo log exists to be protected.
        run_cli(space.database, "--scores", space.scores, "-q")
        before = space.snapshot()
        path = template.format(db=space.database, folder=space.folder)
        extra = ["--then-map"] if option == "--output" else []
        code, _ = run_cli(space.database, "--scores", space.scores, "--dry-run" if dry else "-q",
                          option, path, *extra)  # fmt: skip
        if code != 0 or dry:
            assert space.snapshot() == before
        assert digest(space.database) is not None
        assert sqlite3.connect(space.database).execute("SELECT count(*) FROM images").fetchone()
    finally:
        space.close()


# -- arguments and paths found by a hostile sweep of the commands -----------------------------


def test_an_empty_or_non_utf8_database_argument_is_refused_before_anything_is_opened(base):
    """``xdg-filter ""`` named the current folder and ended in a ValueError traceback; a name
    that is not UTF-8 opened, then SQLite's ATTACH of the undo log (and pycolmap) refused it
    with a UnicodeEncodeError traceback."""
    space = Workspace(base)
    odd = space.folder / "x\udcff.db"  # the byte 0xff, as Python holds it from the shell
    shutil.copy(space.database, odd)
    before = digest(odd)
    for database, why in (("", "an empty path"), (odd, "is not valid UTF-8")):
        for command in (
            [database, "--scores", base[1], "--dry-run"],
            ["report", database, "--out", space.folder / "report"],
        ):
            code, stderr = run_cli(*command)
            assert code == ExitCode.USAGE and why in stderr, stderr
    assert digest(odd) == before
    assert sorted(p.name for p in space.folder.iterdir()) == ["database.db", odd.name]


@pytest.mark.parametrize(
    "option", [["-t", "nan"], ["-t", "inf"], ["--min-inliers", "99999999999999999999"]]
)
def test_a_threshold_that_is_not_a_number_or_a_count_past_sqlite_is_a_usage_error(base, option):
    """NaN passed click's range (every comparison with it is false) and failed later with a
    traceback; a --min-inliers past SQLite's integers raised OverflowError at the query."""
    space = Workspace(base)
    before = digest(space.database)
    code, stderr = run_cli(space.database, "--scores", base[1], *option)
    assert code == ExitCode.USAGE, stderr
    assert digest(space.database) == before and not undo_log_path(space.database).exists()


def test_a_report_folder_that_cannot_be_created_is_an_output_error(base):
    """``xdg-filter report DB --out FILE/sub`` (or under /proc) raised NotADirectoryError from
    the report's mkdir: an output that cannot be written (exit 15), the database untouched."""
    space = Workspace(base)
    (space.folder / "file").write_text("a file")
    before = digest(space.database)
    code, stderr = run_cli("report", space.database, "--out", space.folder / "file" / "sub")
    assert code == ExitCode.OUTPUT and "cannot write the report" in stderr, stderr
    assert digest(space.database) == before


def test_a_shard_count_past_a_million_is_a_usage_error():
    from xdg_filter.errors import UsageError
    from xdg_filter.scorers.shard import MAX_SHARDS, ShardSpec

    assert ShardSpec.parse(f"1/{MAX_SHARDS}").count == MAX_SHARDS
    with pytest.raises(UsageError, match="at most"):
        ShardSpec.parse("1/99999999999999999999")  # int64 overflow in the block arithmetic


@pytest.mark.parametrize("option", ["--scores-out", "--graph-png"])
def test_an_output_never_replaces_a_file_in_the_image_folder(base, option):
    """--scores-out or --graph-png naming a photo replaced it with a table or a picture
    (exit 0, even with --dry-run); a new file beside the photos is still allowed."""
    space = Workspace(base)
    photos = space.folder / "images"
    photos.mkdir()
    photo = photos / "street_00.png"
    photo.write_bytes(b"\x89PNG a user's photo")
    code, stderr = run_cli(
        space.database, "--scores", base[1], "--dry-run", "--images", photos, option, photo
    )
    assert code == ExitCode.USAGE and "a file in the image folder" in stderr, stderr
    assert photo.read_bytes() == b"\x89PNG a user's photo"
    code, stderr = run_cli(
        space.database, "--scores", base[1], "--dry-run", option, photos / "new.png"
    )
    assert code == 0, stderr


@pytest.mark.parametrize(
    "env",
    [
        {"WORLD_SIZE": "abc"},
        {"WORLD_SIZE": ""},
        {"WORLD_SIZE": "2", "RANK": "x"},
        {"WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "zz"},
        {"WORLD_SIZE": "2", "RANK": "5"},  # waited in torch's rendezvous for ever, deaf to SIGTERM
        {"WORLD_SIZE": "2", "RANK": "0"},  # no MASTER_ADDR: torch.distributed cannot start
    ],
)
def test_torchrun_variables_torchrun_would_never_set_are_a_usage_error(base, env):
    from helpers.clirun import xdg_process

    space = Workspace(base)
    before = digest(space.database)
    result = xdg_process(space.database, "--scores", base[1], env=env, timeout=60)
    assert result.returncode == ExitCode.USAGE, result.stderr
    assert "Traceback" not in result.stderr and ("WORLD_SIZE" in result.stderr), result.stderr
    assert digest(space.database) == before
