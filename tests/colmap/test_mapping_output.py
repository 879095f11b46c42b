"""The model folder a mapping writes into: refused before anything is scored when it cannot be."""

from __future__ import annotations

import os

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


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_a_read_only_folder_is_refused(tmp_path):
    parent = tmp_path / "locked"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        with pytest.raises(UsageError, match="is read-only"):
            check_model_output(parent / "new" / "sparse", overwrite=False)
    finally:
        parent.chmod(0o700)


def test_numbered_folders_this_tool_did_not_write_need_overwrite(tmp_path):
    output = tmp_path / "sparse"
    (output / "0").mkdir(parents=True)
    (output / "0" / "cameras.bin").write_bytes(b"someone's model")
    with pytest.raises(UsageError, match="did not write"):
        check_model_output(output, overwrite=False)
    check_model_output(output, overwrite=True)  # refused only without --overwrite
    check_model_output(tmp_path / "not" / "yet" / "there", overwrite=False)  # created later
