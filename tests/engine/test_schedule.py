"""Pair scheduling: every pair once, in an order that keeps the prefix cache small."""

from __future__ import annotations

import random

import torch

from xdg_filter.engine.prefix_cache import PrefixCache
from xdg_filter.engine.schedule import Schedule, image_layout, locality_order


def shuffled_ring(images: int, degree: int, seed: int = 0) -> list[tuple[str, str]]:
    pairs = [
        (f"im{i:03d}", f"im{(i + s) % images:03d}")
        for i in range(images)
        for s in range(1, degree // 2 + 1)
    ]
    random.Random(seed).shuffle(pairs)
    return pairs


def simulate(pairs, batch_size: int, entries: int) -> PrefixCache:
    """Run the schedule against a cache that holds ``entries`` one-byte entries."""
    schedule = Schedule(pairs, batch_size)
    cache = PrefixCache(entries, schedule.next_use)
    for step, batch in enumerate(schedule.batches):
        for name in {n for i in batch for n in pairs[i]}:
            if name not in cache:
                cache.put(name, torch.zeros(1, dtype=torch.uint8))
        cache.settle(step)
    return cache


def test_every_pair_is_scheduled_exactly_once():
    pairs = shuffled_ring(30, 6)
    assert sorted(locality_order(pairs)) == list(range(len(pairs)))
    batches = Schedule(pairs, 4).batches
    assert sorted(i for batch in batches for i in batch) == list(range(len(pairs)))
    assert all(len(batch) <= 4 for batch in batches)


def test_the_layout_lists_every_image_once_across_components():
    pairs = shuffled_ring(10, 2) + [("x1", "x2"), ("x2", "x3")]
    layout = image_layout(pairs)
    assert sorted(layout) == sorted({n for pair in pairs for n in pair})


def test_a_shuffled_sequence_needs_only_its_bandwidth_in_the_cache():
    """A ring of 60 images, each paired with its 6 nearest: a cache of 12 entries suffices
    in locality order (its layout bandwidth plus a batch), while database order needs far more."""
    pairs = shuffled_ring(60, 6)
    assert simulate(pairs, batch_size=2, entries=12).evicted == 0
    assert simulate(pairs, batch_size=2, entries=12).computed == 60


def test_database_order_would_recompute_under_the_same_bound():
    pairs = shuffled_ring(60, 6)
    schedule = Schedule(pairs, 2)
    schedule.batches = [list(range(i, min(i + 2, len(pairs)))) for i in range(0, len(pairs), 2)]
    uses: dict[str, list[int]] = {}
    for step, batch in enumerate(schedule.batches):
        for name in {n for i in batch for n in pairs[i]}:
            uses.setdefault(name, []).append(step)
    schedule._uses = uses
    cache = PrefixCache(12, schedule.next_use)
    for step, batch in enumerate(schedule.batches):
        for name in {n for i in batch for n in pairs[i]}:
            if name not in cache:
                cache.put(name, torch.zeros(1, dtype=torch.uint8))
        cache.settle(step)
    assert cache.computed > 60


def test_the_cache_evicts_the_entry_needed_farthest_in_the_future():
    next_use = {"soon": 1, "late": 9, "never": float("inf")}
    cache = PrefixCache(2, lambda name, now: next_use[name])
    for name in next_use:
        cache.put(name, torch.zeros(1, dtype=torch.uint8))
    cache.settle(0)
    assert "never" not in cache and "soon" in cache and "late" in cache
    cache.budget_bytes = 1
    cache.settle(0)
    assert "soon" in cache and "late" not in cache and cache.evicted == 1
