"""``xdg-filter train`` end to end on CPU: DA3 hub init, train, validate, export, resume."""

from __future__ import annotations

import json

import torch
from click.testing import CliRunner

from xdg_filter.cli_train import train
from xdg_filter.errors import ExitCode
from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.xdg import XDGClassifier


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
