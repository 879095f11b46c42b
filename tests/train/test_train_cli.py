"""``xdg-filter train`` end to end on CPU: DA3 hub init, train, validate, export, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from xdg_filter.cli_train import train
from xdg_filter.errors import ExitCode
from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.xdg import XDGClassifier
from xdg_filter.train.state import STATE_FILE


def write_pairs(path, pairs):
    path.write_text("".join(f"{p.image1.name} {p.image2.name} {p.label}\n" for p in pairs))
    return path


def test_train_command_exports_a_checkpoint_the_scorer_loads_and_resumes(
    demo_pairs, labelled, tmp_path
):
    train_pairs, val_pairs = labelled
    torch.manual_seed(0)
    hub = {
        f"model.backbone.pretrained.{k}": v for k, v in DA3Backbone("small").state_dict().items()
    }
    torch.save(hub, tmp_path / "da3-small.pt")
    train_list = write_pairs(tmp_path / "train.txt", train_pairs[:2])
    val_list = write_pairs(tmp_path / "val.txt", val_pairs)
    out = tmp_path / "run"
    common = [
        "--train", f"{demo_pairs.root}:{train_list}",
        "--val-images-root", str(demo_pairs.root), "--val-pairs", str(val_list),
        "--batch-size", "2", "--resolution", "56", "--out", str(out),
        "--device", "cpu", "--workers", "0", "--json",
    ]  # fmt: skip
    run = CliRunner().invoke(train, [*common, "--init", str(tmp_path / "da3-small.pt"),
                                     "--epochs", "1"])  # fmt: skip
    assert run.exit_code == 0, run.output
    summary = json.loads(run.stdout)
    assert summary["best_epoch"] == 0
    assert set(summary["epochs"][0]["validation"]) >= {"ap", "roc_auc"}
    model = XDGClassifier.from_checkpoint(summary["best_checkpoint"], device="cpu")
    assert model.config.backbone == "small"

    resumed = CliRunner().invoke(train, [*common, "--resume", "--epochs", "2"])
    assert resumed.exit_code == 0, resumed.output
    summary = json.loads(resumed.stdout)
    assert summary["resumed_from_epoch"] == 0
    assert [e["epoch"] for e in summary["epochs"]] == [1]
    assert (out / "checkpoints" / "epoch_01.pth").is_file()


def test_train_command_reports_unreadable_images_before_training(demo_pairs, tmp_path):
    listing = tmp_path / "pairs.txt"
    listing.write_text("street_04.png missing_1.png 1\nstreet_05.png missing_2.png 0\n")
    run = CliRunner().invoke(
        train, ["--train", f"{demo_pairs.root}:{listing}", "--out", str(tmp_path / "run")]
    )
    assert run.exit_code == ExitCode.IMAGES
    assert "2 of 4" in run.output and "missing_1.png" in run.output
    assert not (tmp_path / "run").exists()


def run_train(tmp_path, pairs: str, *args):
    """``train`` on ``pairs`` (ROOT:LIST); the run ends with a documented code, no traceback."""
    out = [] if "--out" in args else ["--out", str(tmp_path / "run")]
    run = CliRunner().invoke(train, ["--train", pairs, *out, *args])
    assert isinstance(run.exception, SystemExit), repr(run.exception)
    assert "Traceback" not in run.stderr
    return run


def real_pairs(demo_pairs) -> str:
    return f"{demo_pairs.root}:{demo_pairs.pairs_txt}"


def missing_images(demo_pairs, tmp_path) -> str:
    """Pairs whose images are missing: exit 8 when they are read, so a check that must come
    first fails fast without it, and never trains."""
    listing = tmp_path / "pairs.txt"
    listing.write_text("missing_1.png missing_2.png 1\n")
    return f"{demo_pairs.root}:{listing}"


@pytest.mark.parametrize("out", ["a file", "/dev/null", "a file/sub", "/proc/x"])
def test_an_out_that_cannot_be_a_folder_is_refused_before_the_images_are_read(
    demo_pairs, tmp_path, out
):
    (tmp_path / "a file").write_text("not a folder")
    out = out if out.startswith("/") else str(tmp_path / out)
    run = run_train(tmp_path, missing_images(demo_pairs, tmp_path), "--out", out)
    assert run.exit_code == ExitCode.USAGE, run.output
    assert f"--out {out}: cannot create the run folder" in run.stderr


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--seed", "-1"),
        ("--seed", "99999999999999999999"),
        ("--workers", "99999999999999999999"),
        ("--lr", "nan"),
        ("--lr", "inf"),
        ("--lr", "0"),
    ],
)
def test_out_of_range_numbers_are_bad_usage(demo_pairs, tmp_path, option, value):
    run = run_train(tmp_path, missing_images(demo_pairs, tmp_path), option, value)
    assert run.exit_code == ExitCode.USAGE, run.output
    assert f"Invalid value for '{option}'" in run.stderr


def truncated_state(path):
    torch.save({"checkpoint": "epoch_00.pth", "optimizer": torch.zeros(1000)}, path)
    path.write_bytes(path.read_bytes()[:300])


@pytest.mark.parametrize(
    "damage",
    [
        lambda path: path.write_bytes(b"garbage bytes, not a pickle"),
        lambda path: path.write_bytes(b""),
        truncated_state,
        lambda path: torch.save({"checkpoint": "epoch_00.pth"}, path),
    ],
    ids=["garbage", "empty", "truncated", "hand-edited"],
)
def test_resume_from_a_damaged_training_state_says_how_to_start_over(demo_pairs, tmp_path, damage):
    (tmp_path / "run").mkdir()
    damage(tmp_path / "run" / STATE_FILE)
    run = run_train(tmp_path, real_pairs(demo_pairs), "--resume")
    assert run.exit_code == ExitCode.USAGE, run.output
    assert f"{STATE_FILE} is damaged" in run.stderr and "start over with a new --out" in run.stderr


def test_an_init_checkpoint_with_keys_that_are_not_strings_is_a_weights_error(demo_pairs, tmp_path):
    torch.save({1: torch.zeros(2)}, tmp_path / "init.pth")
    run = run_train(tmp_path, real_pairs(demo_pairs), "--init", str(tmp_path / "init.pth"))
    assert run.exit_code == ExitCode.WEIGHTS, run.output
    assert "init.pth: not a state dict; keys that are not strings: 1" in run.stderr


@pytest.mark.skipif(not Path("/proc/self/mem").is_file(), reason="needs Linux /proc")
def test_an_init_checkpoint_that_cannot_be_read_is_a_weights_error(demo_pairs, tmp_path):
    run = run_train(tmp_path, real_pairs(demo_pairs), "--init", "/proc/self/mem")
    assert run.exit_code == ExitCode.WEIGHTS, run.output
    assert "cannot read /proc/self/mem: Input/output error" in run.stderr


def test_a_cpu_step_too_large_for_the_memory_is_warned_with_a_batch_size_that_fits():
    """The defaults (16 pairs at 560 px) need about 140 GiB a CPU step with Base; the
    out-of-memory killer ended such a run without a word. The estimate is the measured peak
    per pair, scaled by the pixels."""
    from xdg_filter.cli_train import CPU_GIB_PER_PAIR_AT_560, cpu_memory_warning
    from xdg_filter.engine.batching import GIB
    from xdg_filter.train import Recipe

    warning = cpu_memory_warning("base", Recipe(), 24 * GIB)
    assert warning is not None and "141 GiB" in warning and "--batch-size 2" in warning
    assert cpu_memory_warning("base", Recipe(batch_size=2), 24 * GIB) is None
    small = Recipe(resolution=280, batch_size=64)  # a quarter of the pixels: 1.1 GiB a pair
    assert "--batch-size 22" in cpu_memory_warning("small", small, 24 * GIB)
    assert "a lower --resolution" in cpu_memory_warning("base", Recipe(), 4 * GIB)
    assert CPU_GIB_PER_PAIR_AT_560["small"] < CPU_GIB_PER_PAIR_AT_560["base"]
