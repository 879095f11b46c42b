"""The weight-free cues side by side on the rendered development scenes, pair by pair.

    python examples/compare_cues.py                          # every kind, seeds 0-2
    python examples/compare_cues.py --scene duplicates --seed 0 --seed 1

The scorers ship two cues (the geometric scorer's graph cues, the conflict scorer's
reconstruction); #16 asks for them to be measured against the classical alternatives. Besides
those two and the plain inlier count, this program computes two loop-constraint cues from the
verified two-view geometries alone (no mapping), after Zach, Klopschitz & Pollefeys,
*Disambiguating Visual Relations Using Loop Constraints* (CVPR 2010):

- ``rotation loops``: random spanning trees of the view graph; every pair outside a tree closes
  a loop through it, and the loop is consistent when the composed relative rotations come back
  within ``--loop-error`` degrees of the identity. A pair's score is the share of the loops it
  lies on that are consistent (long cycles, as in the paper, not only triplets).
- ``translation triplets``: every triangle of the view graph whose rotations close; in the first
  image's frame the third camera's direction must be a positive combination of the directions
  to the second camera and from the second to the third (the three centres form a triangle).
  A pair's score is the share of its triangles that close. This is what rotations cannot see
  when a copy is a translated twin (the duplicated boxes: copy B is copy A moved along x, so a
  doppelganger pair's relative rotation is the true one).

Relative poses are recovered from each pair's stored geometry and inliers by COLMAP's own
``estimate_two_view_geometry_pose`` (E, or H for a planar pair, as the mapper initialises; the
dev scenes' matcher stores no relative pose), checked against the renderer's poses on the true
pairs (printed per scene: median rotation error and how many are off by more than the loop
threshold; weak, wide pairs of planar faces are, and a loop through them cannot close).

Each pair is labelled by the renderer: a *doppelganger* pair has under half of its inliers true,
a *true* pair four fifths or more (mixed pairs in between are left out of the measures). Printed
per scene and cue: ROC AUC (the chance that a true pair scores above a doppelganger pair), and
the doppelganger pairs a threshold still keeps when it keeps 90 % / 98 % of the true pairs — a
filter must remove almost every doppelganger pair, so the top of the ranking is what counts; for
the two scorers also what tau = 0.8 keeps and removes.
"""

from __future__ import annotations

import argparse
import sys
import zlib  # noqa: F401 - before pycolmap (see xdg_filter/__init__.py)
from pathlib import Path

import numpy as np
import pycolmap

from xdg_filter.colmap.database import ColmapDatabase, camera_model_name
from xdg_filter.evaluate.pairs import roc_auc as pair_roc_auc
from xdg_filter.scorers.base import ScoringInputs
from xdg_filter.scorers.conflict import ConflictScorer
from xdg_filter.scorers.geometric import GeometricScorer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from evaluate_dev_scenes import DEFAULT_CACHE, KINDS, THRESHOLD, cached_scene, print_table  # noqa: E402

TRUE_SHARE = 0.8  # a true pair: four fifths of its inliers true or more
DOPPELGANGER_SHARE = 0.5  # a doppelganger pair: under half true (the renderer's own label)


def relative_poses(database: Path) -> dict[int, tuple[int, int, np.ndarray, np.ndarray]]:
    """pair_id -> (image1, image2, R, t) with x2 = R x1 + t (image1 the smaller id), from the
    stored geometry and the inliers; pairs without a geometry or a pose are skipped."""
    with ColmapDatabase.open(database, writable=False) as db:
        candidates = db.list_pairs(15).candidates
        cameras = db.read_cameras()
        image_camera = db.image_cameras()
        keypoints = db.read_keypoints()
        rows = {r.pair_id: r for r in db.iter_two_view_geometries([c.pair_id for c in candidates])}
    models = {
        cid: pycolmap.Camera(
            model=camera_model_name(c.model), width=c.width, height=c.height, params=c.params
        )
        for cid, c in cameras.items()
    }
    poses = {}
    for c in candidates:
        row = rows[c.pair_id]
        if row.E is None or row.inlier_matches is None or len(row.inlier_matches) < 8:
            continue
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = row.config
        for name in ("E", "F", "H"):
            if getattr(row, name) is not None:
                setattr(geometry, name, getattr(row, name))
        geometry.inlier_matches = row.inlier_matches
        ok = pycolmap.estimate_two_view_geometry_pose(
            models[image_camera[c.image_id1]],
            keypoints[c.image_id1].astype(np.float64),
            models[image_camera[c.image_id2]],
            keypoints[c.image_id2].astype(np.float64),
            geometry,
        )
        pose = geometry.cam2_from_cam1
        if ok and pose is not None and np.linalg.norm(pose.translation) > 0:
            t = np.asarray(pose.translation, np.float64)
            R = pose.rotation.matrix()
            poses[c.pair_id] = (c.image_id1, c.image_id2, R, t / np.linalg.norm(t))
    return poses


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def directed(poses, a: int, b: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(R_ba, d_ab): b_from_a rotation and the unit direction from a's centre to b's in a's
    frame, or None if the pair has no pose."""
    key = (min(a, b), max(a, b))
    entry = poses.get(key)
    if entry is None:
        return None
    R, t = entry
    if a < b:  # stored as b_from_a: x_b = R x_a + t, so c_b = -R^T t in a's frame
        return R, -R.T @ t
    return R.T, t  # a_from_b inverted: c_b in a's frame is t itself (x_a = R x_b + t at x_b=0)


def find(parent: dict[int, int], n: int) -> int:
    """Union-find root of ``n`` (path halving)."""
    while parent[n] != n:
        parent[n] = parent[parent[n]]
        n = parent[n]
    return n


def rotation_loops(
    poses, trees: int, max_error: float, seed: int, rounds: int = 3
) -> dict[tuple, float]:
    """Share of consistent loops per pair over ``trees`` random spanning trees.

    Zach et al. infer which edges are false from many loops; this is its simple form: the
    first round's trees are uniformly random, each later round draws its trees preferring the
    edges that closed their loops in the round before (Kruskal over weight x uniform noise),
    so the loops come more and more from edges that agree with one another.
    """
    rng = np.random.default_rng(seed)
    edges = list(poses)
    weight = np.ones(len(edges))
    for _ in range(rounds):
        score = loop_round(poses, edges, weight, trees, max_error, rng)
        weight = np.array([0.0 if np.isnan(score[e]) else score[e] for e in edges]) + 0.01
    return score


def loop_round(poses, edges, weight, trees: int, max_error: float, rng) -> dict[tuple, float]:
    nodes = sorted({n for e in edges for n in e})
    consistent = dict.fromkeys(edges, 0)
    total = dict.fromkeys(edges, 0)
    for _ in range(trees):
        order = np.argsort(-weight * rng.random(len(edges)))
        parent_uf = {n: n for n in nodes}
        tree = {n: [] for n in nodes}
        outside = []
        for k in order:
            a, b = edges[k]
            ra, rb = find(parent_uf, a), find(parent_uf, b)
            if ra == rb:
                outside.append(edges[k])
            else:
                parent_uf[ra] = rb
                tree[a].append(b)
                tree[b].append(a)
        # Absolute rotations (i_from_world) along the tree from each component's root.
        rotation, parent, depth = {}, {}, {}
        for root in nodes:
            if root in rotation:
                continue
            rotation[root], parent[root], depth[root] = np.eye(3), None, 0
            stack = [root]
            while stack:
                a = stack.pop()
                for b in tree[a]:
                    if b not in rotation:
                        rotation[b] = directed(poses, a, b)[0] @ rotation[a]
                        parent[b], depth[b] = a, depth[a] + 1
                        stack.append(b)
        for a, b in outside:
            R_ba = directed(poses, a, b)[0]
            ok = angle_deg(R_ba @ rotation[a] @ rotation[b].T) <= max_error
            loop = [(a, b)]
            u, v = a, b
            while u != v:  # the tree path between a and b
                if depth[u] >= depth[v]:
                    loop.append((min(u, parent[u]), max(u, parent[u])))
                    u = parent[u]
                else:
                    loop.append((min(v, parent[v]), max(v, parent[v])))
                    v = parent[v]
            for e in loop:
                total[e] += 1
                consistent[e] += ok
    return {e: consistent[e] / total[e] if total[e] else np.nan for e in edges}


def cone_error(v: np.ndarray, u: np.ndarray, w: np.ndarray) -> float:
    """Angle (degrees) between unit v and the nearest positive combination of u and w."""
    best = min(
        np.degrees(np.arccos(np.clip(v @ u, -1, 1))), np.degrees(np.arccos(np.clip(v @ w, -1, 1)))
    )
    basis = np.stack([u, w], axis=1)
    coef, *_ = np.linalg.lstsq(basis, v, rcond=None)
    if coef[0] > 0 and coef[1] > 0:
        p = basis @ coef
        best = min(best, np.degrees(np.arccos(np.clip(v @ p / np.linalg.norm(p), -1, 1))))
    return float(best)


def translation_triplets(poses, max_error: float) -> dict[tuple, float]:
    """Share of a pair's triangles whose rotations close and whose three centres form a
    triangle (directions within ``max_error`` degrees)."""
    neighbours: dict[int, set[int]] = {}
    for a, b in poses:
        neighbours.setdefault(a, set()).add(b)
        neighbours.setdefault(b, set()).add(a)
    consistent = dict.fromkeys(poses, 0)
    total = dict.fromkeys(poses, 0)
    for a, b in poses:
        for c in neighbours[a] & neighbours[b]:
            if c < b:  # each triangle once, from its two smallest ids (a < b < c)
                continue
            R_ba, d_ab = directed(poses, a, b)
            R_ca, d_ac = directed(poses, a, c)
            R_cb, d_bc = directed(poses, b, c)
            closes = angle_deg(R_cb @ R_ba @ R_ca.T) <= max_error
            if closes:
                d_bc_in_a = R_ba.T @ d_bc  # b's frame to a's
                # c's centre = s d_ab + r d_bc with s, r > 0 and along d_ac
                closes = cone_error(d_ac, d_ab, d_bc_in_a) <= max_error
            for e in ((a, b), (a, c), (b, c)):
                total[e] += 1
                consistent[e] += closes
    return {e: consistent[e] / total[e] if total[e] else np.nan for e in poses}


def roc_auc(true_scores: np.ndarray, dg_scores: np.ndarray) -> float:
    """The project's ROC AUC (ties count half), NaN when a scene lacks one of the labels."""
    if not len(true_scores) or not len(dg_scores):
        return float("nan")
    labels = np.r_[np.ones(len(true_scores), int), np.zeros(len(dg_scores), int)]
    return pair_roc_auc(labels, np.r_[true_scores, dg_scores])


def kept_at(true_scores: np.ndarray, dg_scores: np.ndarray, keep: float) -> int:
    """Doppelganger pairs at or above the threshold that keeps ``keep`` of the true pairs."""
    threshold = np.quantile(true_scores, 1 - keep, method="lower")
    return int((dg_scores >= threshold).sum())


def scene_rows(kind: str, seed: int, args) -> list[dict]:
    demo = cached_scene(args.cache, kind, seed)
    by_id = {truth.image_id: truth for truth in demo.images.values()}
    label = {p.pair_id: p.true_inlier_ratio for p in demo.pairs}
    raw = relative_poses(demo.database_path)
    poses = {(a, b): (R, t) for a, b, R, t in raw.values()}
    pid_of = {(a, b): pid for pid, (a, b, _, _) in raw.items()}

    # The recovered rotations against the renderer's, on the true pairs.
    errors = []
    for pid, (a, b, R, _) in raw.items():
        if label.get(pid, 0) >= TRUE_SHARE:
            ra, rb = (
                by_id[a].cam_from_world.rotation.matrix(),
                by_id[b].cam_from_world.rotation.matrix(),
            )
            errors.append(angle_deg(R @ (rb @ ra.T).T))
    with ColmapDatabase.open(demo.database_path, writable=False) as db:
        candidates = db.list_pairs(15).candidates
        inliers = {c.pair_id: c.num_inliers for c in candidates}
    inputs = ScoringInputs(candidates, demo.database_path, demo.image_path)
    cues = {
        "inlier count": {pid: float(n) for pid, n in inliers.items()},
        "rotation loops": {
            pid_of[e]: s
            for e, s in rotation_loops(poses, args.trees, args.loop_error, seed).items()
        },
        "translation triplets": {
            pid_of[e]: s for e, s in translation_triplets(poses, args.loop_error).items()
        },
        "geometric scorer": GeometricScorer().score(inputs).p_match,
        "conflict scorer": ConflictScorer().score(inputs).p_match,
    }
    rows = []
    for name, scores in cues.items():
        values = {pid: (0.0 if np.isnan(s) else s) for pid, s in scores.items()}  # no loop: 0
        true = np.array([v for pid, v in values.items() if label.get(pid, 0) >= TRUE_SHARE])
        dg = np.array([v for pid, v in values.items() if label.get(pid, 1) < DOPPELGANGER_SHARE])
        row = {
            "scene": f"{kind} {seed}",
            "cue": name,
            "true / dg": f"{len(true)} / {len(dg)}",
            "ROC AUC": f"{roc_auc(true, dg):.2f}",
            "dg kept @90 % true": kept_at(true, dg, 0.9),
            "dg kept @98 % true": kept_at(true, dg, 0.98),
        }
        if name.endswith("scorer"):
            row["at tau: dg kept / true removed"] = (
                f"{int((dg >= THRESHOLD).sum())} / {int((true < THRESHOLD).sum())}"
            )
        rows.append(row)
    print(
        f"{kind} {seed}: rotation of true pairs off the renderer's by "
        f"{np.median(errors):.2f} deg (median), {sum(e > args.loop_error for e in errors)} of "
        f"{len(errors)} by more than {args.loop_error:g}",
        file=sys.stderr,
        flush=True,
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scene", action="append", choices=KINDS, help="default: all kinds")
    parser.add_argument("--seed", action="append", type=int, help="default: 0, 1, 2")
    parser.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    parser.add_argument("--trees", type=int, default=100, help="random spanning trees (loops)")
    parser.add_argument("--loop-error", type=float, default=5.0, help="degrees (loops, triangles)")
    args = parser.parse_args(argv)
    pycolmap.logging.minloglevel = 2
    rows = []
    for kind in args.scene or KINDS:
        for seed in args.seed or (0, 1, 2):
            rows += scene_rows(kind, seed, args)
            print_table(rows[-5:])
    print_table(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
