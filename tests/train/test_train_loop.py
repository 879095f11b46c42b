"""The training loop on CPU: Small DA3 at 56 px on the demo-scene pairs, real torch."""

from __future__ import annotations

import json

import pytest
import torch
from helpers.demo_pairs import tiny_recipe

from xdg_filter.model.da3 import DA3Backbone
from xdg_filter.model.xdg import XDGClassifier
from xdg_filter.train import initial_model, train, validate
from xdg_filter.train.distributed import Processes
from xdg_filter.train.loop import LOG_FILE
from xdg_filter.train.state import BEST_FILE, STATE_FILE, TrainingError


def small_model(seed: int = 0) -> XDGClassifier:
    return initial_model(None, "small", seed)[0]


def weights(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


@pytest.fixture(scope="module")
def straight_run(labelled, tmp_path_factory):
    """Two epochs of two one-pair steps each, validated after each epoch."""
    train_pairs, val_pairs = labelled[0][:2], labelled[1]
    model = small_model()
    before = weights(model)
    out = tmp_path_factory.mktemp("straight")
    result = train(model, train_pairs, out, tiny_recipe(), val_pairs, device="cpu", progress=False)
    return model, before, out, result


def test_loss_decreases_over_a_few_steps(labelled, tmp_path):
    # Three steps, one per epoch, on one batch of four pairs. lr 1e-5 without warm-up: on a
    # random backbone the first Adam steps at the recipe's 1e-4 overshoot (the loss oscillates).
    train_pairs, _ = labelled
    recipe = tiny_recipe(
        batch_size=4, epochs=3, lr=1e-5, warmup_epochs=0, flip_prob=0.0, transposes=False,
        sizes=((560, 560),),
    )  # fmt: skip
    model = small_model(1)
    cpu = torch.device("cpu")
    before = validate(model, train_pairs, recipe, cpu, Processes())["loss"]
    train(model, train_pairs, tmp_path, recipe, device="cpu", progress=False)
    after = validate(model, train_pairs, recipe, cpu, Processes())["loss"]
    assert after < 0.97 * before
    steps = [line for line in (tmp_path / LOG_FILE).read_text().splitlines() if '"step"' in line]
    assert len(steps) == 3


def test_resume_continues_bit_identically(labelled, straight_run, tmp_path):
    train_pairs, val_pairs = labelled[0][:2], labelled[1]
    straight_model = straight_run[0]
    half = small_model()
    train(half, train_pairs, tmp_path, tiny_recipe(epochs=1), val_pairs, device="cpu",
          progress=False)  # fmt: skip
    resumed = small_model(seed=99)  # every weight comes from the training state
    result = train(resumed, train_pairs, tmp_path, tiny_recipe(epochs=2), val_pairs,
                   device="cpu", resume=True, progress=False)  # fmt: skip
    assert result.resumed_from_epoch == 0 and [e.epoch for e in result.epochs] == [1]
    expected = straight_model.state_dict()
    for key, value in resumed.state_dict().items():
        assert torch.equal(value, expected[key]), key
    assert result.epochs[0].validation == straight_run[3].epochs[1].validation


def test_resume_refuses_a_changed_recipe(labelled, straight_run):
    train_pairs, val_pairs = labelled[0][:2], labelled[1]
    with pytest.raises(TrainingError, match="lr"):
        train(small_model(), train_pairs, straight_run[2], tiny_recipe(epochs=3, lr=3e-4),
              val_pairs, device="cpu", resume=True, progress=False)  # fmt: skip


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (lambda state: state.pop("recipe"), "no recipe"),
        (lambda state: state["recipe"].update(momentum=0.9), "its recipe: .*'momentum'"),
        (lambda state: state["recipe"].update(flip_prob=2), "its recipe: flip_prob"),
    ],
    ids=["no recipe", "unknown recipe key", "bad recipe value"],
)
def test_resume_refuses_a_hand_edited_training_state(
    labelled, straight_run, tmp_path, edit, reason
):
    state = torch.load(straight_run[2] / STATE_FILE, weights_only=True)
    edit(state)
    torch.save(state, tmp_path / STATE_FILE)
    with pytest.raises(TrainingError, match=rf"{STATE_FILE} is damaged \({reason}.*new --out"):
        train(small_model(), labelled[0][:2], tmp_path, tiny_recipe(), device="cpu",
              resume=True, progress=False)  # fmt: skip


def test_a_new_run_refuses_to_overwrite_a_training_run(labelled, straight_run):
    with pytest.raises(TrainingError, match="--resume"):
        train(small_model(), labelled[0], straight_run[2], tiny_recipe(), device="cpu")


def test_every_epoch_checkpoint_loads_strictly_in_the_scorer(labelled, straight_run):
    model, _, out, result = straight_run
    assert [e.checkpoint.name for e in result.epochs] == ["epoch_00.pth", "epoch_01.pth"]
    checkpoint = result.epochs[-1].checkpoint
    scorer = XDGClassifier.from_checkpoint(checkpoint, device="cpu", dtype="fp32")
    images = torch.rand(2, 2, 3, 28, 42)
    model.eval()
    with torch.no_grad():
        expected = model(images).softmax(-1)[:, 1]
    assert torch.allclose(scorer.predict(images), expected, atol=1e-6)
    XDGClassifier.from_checkpoint(out / BEST_FILE, device="cpu")


def test_only_lora_camera_token_fusion_and_head_change(straight_run):
    model, before, _, _ = straight_run
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    trainable = {k for k, p in model.named_parameters() if p.requires_grad}
    assert changed <= trainable
    assert all(".lora_" in k or k.endswith("camera_token") or k.startswith(
        ("raw_agg_mlp.", "classifier.")) for k in trainable)  # fmt: skip
    assert any(".lora_b." in k for k in changed)
    assert any(k.endswith("camera_token") for k in changed)
    assert any(k.startswith("raw_agg_mlp.") for k in changed)
    assert any(k.startswith("classifier.") for k in changed)


def test_validation_metrics_best_checkpoint_and_log_are_written(straight_run):
    _, _, out, result = straight_run
    for epoch in result.epochs:
        assert set(epoch.validation) >= {
            "ap", "roc_auc", "precision_at_recall_0.85", "recall_at_precision_0.99", "loss"
        }  # fmt: skip
    best = max(result.epochs, key=lambda e: e.validation["ap"])
    assert result.best_epoch == best.epoch
    assert (out / BEST_FILE).read_bytes() == best.checkpoint.read_bytes()
    records = [json.loads(line) for line in (out / LOG_FILE).read_text().splitlines()]
    events = [r["event"] for r in records]
    assert events == ["start", "step", "step", "epoch", "step", "step", "epoch", "done"]
    steps = [r for r in records if r["event"] == "step"]
    assert [r["step"] for r in steps] == [0, 1, 2, 3]
    assert all(r["loss"] > 0 for r in steps)
    # 2 steps per epoch, the first epoch warming up: the lr each step ran at.
    assert [r["lr"] for r in steps] == pytest.approx([0.5e-4, 1e-4, 1e-4, 1e-4], rel=1e-12)
    assert (out / STATE_FILE).is_file()


def test_da3_hub_init_loads_the_backbone_with_zero_effect_lora_and_fresh_heads(tmp_path):
    torch.manual_seed(0)
    da3 = DA3Backbone("small")
    hub = {f"model.backbone.pretrained.{k}": v for k, v in da3.state_dict().items()}
    hub["model.head.scratch.weight"] = torch.zeros(3)  # DA3's depth head: ignored
    torch.save(hub, tmp_path / "da3-small.pt")
    model, description = initial_model(tmp_path / "da3-small.pt")
    assert "DA3-small hub weights" in description
    assert torch.equal(model.da3.blocks[3].attn.qkv.linear.weight, da3.blocks[3].attn.qkv.weight)
    assert all(not m.lora_b.weight.any() for m in model.da3.modules() if hasattr(m, "lora_b"))
    with pytest.raises(Exception, match="--backbone base"):
        initial_model(tmp_path / "da3-small.pt", backbone="base")


def test_a_checkpoint_that_cannot_be_written_is_an_output_error_keeping_what_was_saved(
    labelled, tmp_path
):
    """A write into the run folder that fails mid-training (a disk filling up; here a file
    where the checkpoints folder must be) raised the OSError with a traceback; it says what
    stays and how to go on (exit 15), and leaves no partial file."""
    from xdg_filter.errors import ExitCode, OutputError

    (tmp_path / "checkpoints").write_text("not a folder")
    with pytest.raises(OutputError, match="--resume continues") as raised:
        train(small_model(), labelled[0][:1], tmp_path, tiny_recipe(epochs=1), device="cpu",
              progress=False)  # fmt: skip
    assert raised.value.code == ExitCode.OUTPUT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoints", LOG_FILE]
