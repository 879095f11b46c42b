"""The recipe (paper §3.2) as numbers: schedule, sizes, flips and the focal loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers.demo_pairs import tiny_recipe

from xdg_filter.train.recipe import (
    Recipe,
    focal_loss,
    learning_rate,
    make_scheduler,
    plan_epoch,
    steps_per_epoch,
    training_sizes,
)


def scheduled_lrs(recipe: Recipe, per_epoch: int) -> list[float]:
    """The lr each optimizer step runs at, driven through a real AdamW and LambdaLR."""
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=recipe.lr)
    scheduler = make_scheduler(optimizer, per_epoch, recipe)
    lrs = []
    for _ in range(recipe.epochs * per_epoch):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return lrs


def test_schedule_warms_up_linearly_over_the_first_epoch_then_holds_until_epoch_3():
    lrs = scheduled_lrs(Recipe(), per_epoch=4)
    assert lrs[:4] == pytest.approx([0.25e-4, 0.5e-4, 0.75e-4, 1e-4], rel=1e-12)
    assert lrs[4:12] == pytest.approx([1e-4] * 8, rel=1e-12)  # epochs 1 and 2


def test_schedule_decays_by_0_8_per_epoch_from_epoch_3_to_0_21x_in_the_last():
    per_epoch = 4
    lrs = scheduled_lrs(Recipe(), per_epoch)
    for epoch in range(3, 10):
        expected = 1e-4 * 0.8 ** (epoch - 2)
        assert lrs[epoch * per_epoch : (epoch + 1) * per_epoch] == pytest.approx(
            [expected] * per_epoch, rel=1e-12
        )
    assert lrs[-1] == pytest.approx(0.2097152e-4, rel=1e-12)


def test_schedule_never_goes_below_the_floor():
    recipe = Recipe(epochs=60, min_lr=1e-8)
    lrs = scheduled_lrs(recipe, per_epoch=2)
    assert min(lrs) == pytest.approx(1e-8, rel=1e-12)
    first_floored = next(i for i, lr in enumerate(lrs) if lr <= 1e-8 * (1 + 1e-9))
    # 1e-4 * 0.8^(e-2) < 1e-8 from epoch e = 44 on.
    assert first_floored // 2 == 2 + math.ceil(math.log(1e-4) / math.log(0.8))
    assert learning_rate(1e-4, 10_000, 2, recipe) == 1e-8


def test_schedule_follows_each_group_s_own_base_lr():
    recipe = Recipe(lr=1e-4, backbone_lr=1e-5)
    groups = [{"params": [torch.nn.Parameter(torch.zeros(1))], "lr": lr} for lr in (1e-4, 1e-5)]
    optimizer = torch.optim.AdamW(groups)
    scheduler = make_scheduler(optimizer, 1, recipe)
    for _ in range(5):
        optimizer.step()
        scheduler.step()
    # Step 5 is in epoch 5: 0.8^3 of each base lr.
    assert [g["lr"] for g in optimizer.param_groups] == pytest.approx(
        [1e-4 * 0.8**3, 1e-5 * 0.8**3], rel=1e-12
    )


def test_reference_sizes_are_the_four_landscape_sizes_and_their_transposes():
    assert training_sizes(Recipe()) == [
        (560, 560), (420, 560), (364, 560), (322, 560), (560, 420), (560, 364), (560, 322),
    ]  # fmt: skip


def test_resolution_scales_every_size_to_patch_multiples():
    sizes = training_sizes(Recipe(resolution=112))
    assert sizes == [(112, 112), (84, 112), (70, 112), (70, 112), (112, 84), (112, 70), (112, 70)]
    assert all(h % 14 == 0 and w % 14 == 0 for h, w in training_sizes(tiny_recipe()))


def test_pairs_are_flipped_at_the_stated_rate():
    for flip_prob in (0.5, 0.2):
        recipe = Recipe(batch_size=16, flip_prob=flip_prob, seed=3)
        flips = [f for e in range(20) for b in plan_epoch(500, recipe, e) for f in b.flips]
        n = len(flips)
        assert n == 20 * 500
        sigma = math.sqrt(flip_prob * (1 - flip_prob) / n)
        assert abs(np.mean(flips) - flip_prob) < 4 * sigma


def test_batch_sizes_are_drawn_uniformly_from_the_seven_candidates():
    recipe = Recipe(batch_size=2, seed=5)
    sizes = training_sizes(recipe)
    drawn = [sizes.index(b.size) for e in range(10) for b in plan_epoch(1400, recipe, e)]
    counts = np.bincount(drawn, minlength=7)
    expected = len(drawn) / 7
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 22.5  # 6 degrees of freedom: p = 0.001


def test_the_plan_is_a_function_of_seed_and_epoch():
    recipe = Recipe(batch_size=4, seed=11)
    assert plan_epoch(50, recipe, 3) == plan_epoch(50, recipe, 3)
    assert plan_epoch(50, recipe, 3) != plan_epoch(50, recipe, 4)
    batches = plan_epoch(50, recipe, 0)
    assert sorted(i for b in batches for i in b.indices) == list(range(50))
    assert len(batches) == steps_per_epoch(50, recipe) == 13


def test_ddp_shards_partition_each_batch_and_drop_a_batch_too_small_to_share():
    recipe = Recipe(batch_size=2, seed=1)
    batches = plan_epoch(9, recipe, 0, world_size=2)  # 4 pairs per step: 4 + 4, 1 left over
    assert len(batches) == steps_per_epoch(9, recipe, 2) == 2
    for batch in batches:
        shards = [batch.shard(rank, 2) for rank in range(2)]
        assert sorted(shards[0].indices + shards[1].indices) == sorted(batch.indices)
        assert all(len(s.indices) == 2 and s.size == batch.size for s in shards)


def test_focal_loss_with_gamma_0_is_cross_entropy_and_gamma_1_down_weights_easy_pairs():
    logits = torch.tensor([[2.0, -1.0], [0.3, 0.1], [-3.0, 3.0]])
    labels = torch.tensor([0, 1, 1])
    ce = torch.nn.functional.cross_entropy(logits, labels, reduction="none")
    assert focal_loss(logits, labels, 0.0) == pytest.approx(float(ce.mean()))
    p_true = torch.exp(-ce)
    assert focal_loss(logits, labels, 1.0) == pytest.approx(float(((1 - p_true) * ce).mean()))
