"""Many workers, one answer: torchrun ranks and --shard K/N slices against one process."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from helpers.clirun import xdg, xdg_json
from helpers.synthetic import file_hash

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.errors import ExitCode
from xdg_filter.graph import images_on_several_parts, partition_pairs
from xdg_filter.scorers.shard import shard_of

RESOLUTION = 56  # 4 x 4 patches: the mechanics, not the model, are under test


@pytest.fixture(scope="module")
def threshold(demo_scene, small_weights, tmp_path_factory):
    """The median score of the random model, so that about half the pairs are removed."""
    scores = tmp_path_factory.mktemp("tau") / "scores.tsv"
    base = xdg_args(demo_scene, small_weights, "0.5")
    result = xdg(demo_scene.database_path, *base, "--dry-run", "-q", "--scores-out", scores)
    assert result.exit_code == 0, result.stderr
    p = [float(line.split("\t")[2]) for line in scores.read_text().splitlines()[1:]]
    return f"{float(np.median(p)):.6f}"


def xdg_args(demo_scene, small_weights, threshold):
    return [
        "--images",
        demo_scene.image_path,
        "--scorer",
        "xdg",
        "--weights",
        small_weights,
        "--resolution",
        RESOLUTION,
        "--dtype",  # one rank's batches differ from one process's: bf16 would round apart
        "fp32",
        "-t",
        threshold,
    ]


def torchrun(*args, nproc=2, timeout=300, env=None):
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",  # a free local port for the rendezvous
            "--nproc-per-node",
            str(nproc),
            "-m",
            "xdg_filter",
            *map(str, args),
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def decisions(report: dict) -> list[tuple[str, str, float]]:
    return [(r["image1"], r["image2"], r["p_match"]) for r in report["removed"]]


def test_locality_partition_balances_pairs_and_shares_fewer_images_than_round_robin():
    rng = np.random.default_rng(0)
    ids = rng.permutation(np.arange(1, 201)).tolist()  # image ids unrelated to the walk
    pairs = [
        (min(ids[i], ids[j]), max(ids[i], ids[j]))
        for i in range(200)
        for j in range(i + 1, min(200, i + 11))
    ]
    for parts in (2, 4):
        assignment = partition_pairs(sorted(ids), pairs, parts)
        sizes = np.bincount(assignment, minlength=parts)
        assert sizes.max() - sizes.min() <= 1
        round_robin = np.arange(len(pairs)) % parts
        assert images_on_several_parts(pairs, assignment) < 0.5 * images_on_several_parts(
            pairs, round_robin
        )


def test_partition_is_deterministic_and_covers_every_pair_once(demo_scene):
    with ColmapDatabase.open(demo_scene.database_path, writable=False) as db:
        candidates = db.list_pairs().candidates
        ids = list(db.image_names())
    slices = [shard_of(candidates, ids, k, 3) for k in range(3)]
    assert sorted(c.pair_id for s in slices for c in s) == sorted(c.pair_id for c in candidates)
    assert [c.pair_id for c in shard_of(candidates, ids, 1, 3)] == [c.pair_id for c in slices[1]]


def test_shards_merge_to_exactly_the_single_process_decisions(
    demo_scene, small_weights, threshold, scene_copy, tmp_path
):
    args = xdg_args(demo_scene, small_weights, threshold)
    code, single = xdg_json(scene_copy, *args, "--dry-run")
    assert code == 0 and 0 < single["pairs"]["removed"] < single["pairs"]["candidates"]
    files = []
    for k in (1, 2, 3):
        files.append(tmp_path / f"shard{k}.tsv")
        result = xdg(scene_copy, *args, "--shard", f"{k}/3", "--scores-out", files[-1])
        assert result.exit_code == 0, result.stderr
    merged_args = [a for f in files for a in ("--scores", f)]
    code, merged = xdg_json(scene_copy, *merged_args, "-t", threshold, "--dry-run")
    assert code == 0 and merged["scorer"] == "file"
    assert [d[:2] for d in decisions(merged)] == [d[:2] for d in decisions(single)]
    # the TSV keeps 6 decimals
    assert np.allclose(
        [d[2] for d in decisions(merged)], [d[2] for d in decisions(single)], atol=1e-6
    )


@pytest.fixture
def three_shards(demo_scene, small_weights, threshold, scene_copy, tmp_path):
    args = xdg_args(demo_scene, small_weights, threshold)
    files = [tmp_path / f"s{k}.tsv" for k in (1, 2, 3)]
    for k, f in enumerate(files, start=1):
        assert xdg(scene_copy, *args, "--shard", f"{k}/3", "--scores-out", f).exit_code == 0
    return files


def test_a_missing_shard_is_detected(scene_copy, three_shards):
    result = xdg(scene_copy, "--scores", three_shards[0], "--scores", three_shards[2], "--dry-run")
    assert result.exit_code == ExitCode.SCORES and "missing shard(s) 2/3" in result.stderr


def test_an_overlapping_shard_is_detected(scene_copy, three_shards):
    files = [*three_shards, three_shards[1]]
    result = xdg(scene_copy, *[a for f in files for a in ("--scores", f)], "--dry-run")
    assert result.exit_code == ExitCode.SCORES and "overlapping shards" in result.stderr


def test_shards_of_another_candidate_set_are_refused(scene_copy, three_shards):
    files = [a for f in three_shards for a in ("--scores", f)]
    result = xdg(scene_copy, *files, "--min-inliers", "40", "--dry-run")
    assert result.exit_code == ExitCode.SCORES and "another candidate set" in result.stderr


def test_the_whole_graph_scorer_cannot_be_sharded(scene_copy, tmp_path):
    result = xdg(
        scene_copy, "--scorer", "geometric", "--shard", "1/2", "--scores-out", tmp_path / "x.tsv"
    )
    assert result.exit_code == ExitCode.USAGE and "whole match graph" in result.stderr


@pytest.mark.slow
def test_torchrun_with_two_workers_gives_the_single_process_decisions_and_edit(
    demo_scene, small_weights, threshold, scene_copy, tmp_path
):
    args = xdg_args(demo_scene, small_weights, threshold)
    code, single = xdg_json(scene_copy, *args, "--dry-run")
    assert code == 0
    run = torchrun(scene_copy, *args, "--json", "-q")
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout)  # only rank 0 reports
    assert [d[:2] for d in decisions(report)] == [d[:2] for d in decisions(single)]
    assert np.allclose(
        [d[2] for d in decisions(report)], [d[2] for d in decisions(single)], atol=1e-5
    )
    assert report["edit"] is not None and report["pairs"] == single["pairs"]
    assert report["scorer_details"]["workers"] == 2
    assert 0 <= report["scorer_details"]["images_on_several_workers"] < 1
    # rank 0 alone edited: exactly one run in the undo log, and it undoes cleanly
    assert xdg(scene_copy, "--undo", "-q").exit_code == 0
    assert xdg(scene_copy, "--undo", "-q").exit_code == ExitCode.UNDO


@pytest.mark.slow
def test_a_failing_worker_fails_the_run_loudly_and_nothing_is_edited(
    demo_scene, small_weights, threshold, scene_copy, tmp_path
):
    import shutil

    with ColmapDatabase.open(scene_copy, writable=False) as db:
        candidates = db.list_pairs().candidates
        names = db.image_names()
    rank1 = shard_of(candidates, list(names), 1, 2)
    rank0_images = {n for c in shard_of(candidates, list(names), 0, 2) for n in (c.name1, c.name2)}
    victim = next(n for c in rank1 for n in (c.name1, c.name2) if n not in rank0_images)
    images = tmp_path / "images"
    shutil.copytree(demo_scene.image_path, images)
    (images / victim).write_bytes(b"not a png")
    before = file_hash(scene_copy)
    args = xdg_args(demo_scene, small_weights, threshold)
    args[1] = images
    run = torchrun(scene_copy, *args, "-q")
    assert run.returncode != 0
    assert "rank 1 of 2" in run.stderr and victim in run.stderr
    assert file_hash(scene_copy) == before


@pytest.mark.slow
def test_a_killed_worker_costs_only_its_unfinished_pairs_and_a_rerun_gives_the_same_result(
    demo_scene, small_weights, threshold, scene_copy, tmp_path
):
    from xdg_filter.engine.score_store import store_path_for

    args = [*xdg_args(demo_scene, small_weights, threshold), "--batch-size", "4"]
    code, single = xdg_json(scene_copy, *args, "--dry-run", "--no-score-cache")
    assert code == 0
    before = file_hash(scene_copy)
    killed = torchrun(
        scene_copy,
        *args,
        "-q",
        env={"XDG_FILTER_FAULT": "after-score-commit", "XDG_FILTER_FAULT_RANK": "1"},
    )
    assert killed.returncode != 0
    assert file_hash(scene_copy) == before  # rank 0 never reached the edit
    store = store_path_for(scene_copy)
    with sqlite3.connect(store) as conn:
        (kept,) = conn.execute("SELECT count(*) FROM scores").fetchone()
    assert 0 < kept < single["pairs"]["candidates"]  # what was scored before the kill survived
    rerun = torchrun(scene_copy, *args, "--json", "-q")
    assert rerun.returncode == 0, rerun.stderr
    report = json.loads(rerun.stdout)
    assert [d[:2] for d in decisions(report)] == [d[:2] for d in decisions(single)]
    assert np.allclose(
        [d[2] for d in decisions(report)], [d[2] for d in decisions(single)], atol=1e-5
    )
