"""The model folder a mapping writes into: refused before anything is scored when it cannot be."""

from __future__ import annotations

import pytest

from xdg_filter.colmap.mapping import check_model_output
from xdg_filter.errors import UsageError


def test_a_file_is_refused_as_a_model_folder(tmp_path):
    target = tmp_path / "sparse"
    target.write_text("not a folder\n")
    with pytest.raises(UsageError, match=r"^--output \S+sparse: is a file; give a folder$"):
        check_model_output(target, overwrite=False)
    assert target.read_text() == "not a folder\n"


def test_a_folder_below_a_file_is_refused(tmp_path):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("mine\n")
    with pytest.raises(UsageError, match=r"^--output .*: cannot create .*notes\.txt is a file\)"):
        check_model_output(blocker / "sparse", overwrite=False)
    assert blocker.read_text() == "mine\n"


def test_a_read_only_folder_is_refused(synthetic, scores_file, tmp_path):
    """Checked by a process that the folder's mode binds (root runs it in a user namespace
    without root's capabilities, since root may write anywhere): the library's check, then the
    command line, which refuses the run before scoring (exit 2) and leaves the database as it
    was."""
    from helpers.synthetic import row_hashes
    from helpers.unprivileged import read_only_folder, run_unprivileged, why_not_unprivileged

    locked = read_only_folder(tmp_path / "locked")
    try:
        if (why := why_not_unprivileged(locked)) is not None:
            pytest.skip(why)
        check = (
            "from pathlib import Path\n"
            "from xdg_filter.colmap.mapping import check_model_output\n"
            "from xdg_filter.errors import UsageError\n"
            "try:\n"
            f"    check_model_output(Path({str(locked / 'new' / 'sparse')!r}), overwrite=False)\n"
            "except UsageError as err:\n"
            "    print(err)\n"
        )
        run = run_unprivileged(["-c", check])
        assert run.returncode == 0, run.stderr
        assert f"(the folder {locked} is read-only)" in run.stdout

        before = row_hashes(synthetic.database)
        run = run_unprivileged(
            ["-m", "xdg_filter", synthetic.database, "--scores", scores_file, "--then-map"]
            + ["--output", locked / "new" / "sparse"]
        )
        assert run.returncode == 2, run.stderr
        assert f"cannot create the folder (the folder {locked} is read-only)" in run.stderr
        assert "Traceback" not in run.stderr
        assert row_hashes(synthetic.database) == before
        assert not (locked / "new").exists()
    finally:
        locked.chmod(0o700)


def test_numbered_folders_this_tool_did_not_write_need_overwrite(tmp_path):
    output = tmp_path / "sparse"
    (output / "0").mkdir(parents=True)
    (output / "0" / "cameras.bin").write_bytes(b"someone's model")
    with pytest.raises(UsageError, match="did not write"):
        check_model_output(output, overwrite=False)
    check_model_output(output, overwrite=True)  # refused only without --overwrite
    check_model_output(tmp_path / "not" / "yet" / "there", overwrite=False)  # created later


def test_an_image_registered_in_two_models_is_counted_once(tmp_path):
    """pycolmap 4.2.1's incremental mapper can register an image in a later model too (seen on
    the rendered near-symmetric box, seed 5: 32 + 7 models of 32 images, the 7 in both); the
    total said "39/32 images" registered."""
    from xdg_filter.colmap.mapping import MappingResult, ModelSummary
    from xdg_filter.report import fmt_mapping

    names = [f"img_{k:02d}.png" for k in range(32)]
    models = (
        ModelSummary(32, 1200, 0.31, tuple(names), tmp_path / "0"),
        ModelSummary(7, 150, 0.42, tuple(names[21:28]), tmp_path / "1"),
    )
    result = MappingResult("incremental", models, 32, tmp_path, 3.0)
    assert result.registered_total == 32 and result.in_several_models == 7
    assert result.to_json()["registered_total"] == 32
    assert "32 + 7 registered (32/32 images; 7 in two models or more)" in fmt_mapping(result)
    alone = MappingResult("incremental", models[:1], 40, tmp_path, 3.0)
    assert alone.in_several_models == 0 and "(32/40 images)," in fmt_mapping(alone)
