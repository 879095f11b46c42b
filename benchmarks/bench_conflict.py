"""Scale benchmark of the conflict scorer: seconds and peak memory, and the share of mapping.

    python benchmarks/bench_conflict.py                          # 10,000 images, 1,000,000 pairs
    python benchmarks/bench_conflict.py --images 1000 --pairs 100000          # a tenth
    python benchmarks/bench_conflict.py --baseline     # and without pair cuts, capture order, bound

pycolmap cannot map 10,000 images on a 2-core machine in a benchmark's time (its synthetic
dataset generator alone took 103 s for 1,000 images), so the scorer's own part is measured on a
synthetic first reconstruction built in numpy (:class:`~xdg_filter.scorers.conflict.ModelView`):
cameras along a walk facing a wall of 3D points, each camera observing the points within its
view, every image paired with its next ``pairs / images`` images, inliers = the points a pair
shares. No fold: every candidate split is evaluated and none is taken (the search is the cost;
a taken split only adds a search on each side), then step 8 (each pair's inliers carried
through the model: every pair agrees with it here, so none is contradicted) and step 9 (the
breaks the last model leaves: none here, so step 10, which maps again only beside such a break,
costs nothing), and apart from
the score, step 6's check of a split against the next mapping (here the same view) for two
splits: the walk's halves and its even and odd images (half of all pairs across). Each size runs in
a fresh process, so its peak memory (ru_maxrss) is its own; a tenth-size run in the same call
shows how it grows. The share spent in mapping is measured on real scenes in the README's
scene table (``details`` of the scorer: ``mapping_seconds`` against ``seconds``).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

POINT_SPACING = 0.6  # world units between wall points
VIEW_HALF_WIDTH = 30.0  # a camera observes the wall points within this distance along x
CAMERA_SPACING = 0.5
# Wide enough that every point a camera observes (within VIEW_HALF_WIDTH) lies inside its
# image: 500 px per unit at depth 10 is 50 px per unit along the wall.
IMAGE_WIDTH = int(2 * VIEW_HALF_WIDTH * 50)


def synthetic_view(num_images: int, num_pairs: int):
    """A ModelView of a walk past a wall, the candidate pairs and their inlier matches."""
    import pycolmap

    from xdg_filter.scorers.conflict import ModelView

    camera = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.PINHOLE, 500.0, IMAGE_WIDTH, 1000
    )
    centers = np.arange(num_images) * CAMERA_SPACING
    num_points = int((centers[-1] + 2 * VIEW_HALF_WIDTH) / POINT_SPACING) + 1
    px = np.arange(num_points) * POINT_SPACING - VIEW_HALF_WIDTH
    xyz = np.stack([px, np.full(num_points, 10.0), np.zeros(num_points)], axis=1)
    first = np.searchsorted(px, centers - VIEW_HALF_WIDTH)
    last = np.searchsorted(px, centers + VIEW_HALF_WIDTH)
    counts = last - first
    obs_image = np.repeat(np.arange(num_images), counts)
    obs_point = np.concatenate([np.arange(a, b) for a, b in zip(first, last, strict=True)])
    # Camera looks along +y: x_cam = x - c, y_cam = -z, z_cam = y.
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    poses = np.zeros((num_images, 3, 4))
    poses[:, :, :3] = R
    poses[:, :, 3] = -(np.stack([centers, np.zeros(num_images), np.zeros(num_images)], 1) @ R.T)
    cam_points = xyz[obs_point] - np.stack([centers[obs_image], 0 * obs_image, 0 * obs_image], 1)
    obs_xy = np.stack(
        [500.0 * cam_points[:, 0] / 10.0 + IMAGE_WIDTH / 2, np.full(len(obs_point), 500.0)],
        axis=1,
    )
    keypoint_point = {i: np.arange(first[i], last[i], dtype=np.int64) for i in range(num_images)}
    view = ModelView(
        image_ids=np.arange(1, num_images + 1, dtype=np.int64),
        cam_from_world=poses,
        cameras=[camera] * num_images,
        sizes=np.tile([float(IMAGE_WIDTH), 1000.0], (num_images, 1)),
        obs_image=obs_image,
        obs_point=obs_point,
        obs_xy=obs_xy,
        xyz=xyz,
        keypoint_point=keypoint_point,
        starts=np.concatenate([[0], np.cumsum(counts)]),
        names=tuple(f"IMG_{k + 1:05d}.jpg" for k in range(num_images)),  # in capture order
    )
    # Every keypoint is an observation here, so step 7 (re-localisation) reads the correspondences
    # of every image and re-localises none (each fits its pose): its cost without its RANSACs.
    view.keypoint_source = lambda row: view.obs_xy[view.observations(row)]
    window = int(np.ceil(num_pairs / num_images))
    pairs, inliers = [], {}
    for i in range(num_images):
        for j in range(i + 1, min(num_images, i + window + 1)):
            common = np.arange(first[j], last[i])
            if len(common) < 15 or len(pairs) >= num_pairs:
                continue
            pair_id = pycolmap.image_pair_to_pair_id(i + 1, j + 1)
            pairs.append((pair_id, i + 1, j + 1))
            inliers[pair_id] = np.stack([common - first[i], common - first[j]], 1).astype(np.uint32)
    return view, pairs, inliers


# The search without the parts between two tree edges (``pair_cuts=0``) and without the
# capture-order candidates (``sequence_breaks=0``): the baselines that show what those
# candidates cost, in the same run. (The walk is named in capture order and its model uses
# every pair of consecutive photos: the capture order finds no break, so what it costs here is
# the look for one — the name sort and a pass over the pairs per search.)
SEARCHES = {
    "default": {},
    "without pair cuts": {"pair_cuts": 0},
    "without capture order": {"sequence_breaks": 0},
    # Session 16's test of a candidate, its conflict against 0.6, without step 3's bound.
    "without the bound": {"bound_z": None, "min_conflict": 0.6},
    # Session 20's test (the bound alone at 0.5), without session 21's standing (level_z).
    "without the standing": {"level_z": None, "min_conflict": 0.5},
    # Session 24's default without session 23's stretch between two capture breaks.
    "without the stretch rule": {"break_inliers": None},
}


def measure(num_images: int, num_pairs: int, search: str) -> dict:
    from xdg_filter.scorers.conflict import ConflictScorer, Split, pairs_inside
    from xdg_filter.scorers.splits import capture_order_holds, capture_order_support

    start = time.perf_counter()
    view, pairs, inliers = synthetic_view(num_images, num_pairs)
    built = time.perf_counter() - start
    scorer = ConflictScorer(**SEARCHES[search])
    start = time.perf_counter()
    p, details = scorer.score_models([view], pairs, inliers)
    # Step 8 runs once, on the last round's model (score_rounds): here on the same view.
    step8 = time.perf_counter()
    contradicted = scorer.contradicted([view], pairs, inliers)
    step9 = time.perf_counter()
    step8 = step9 - step8
    # Step 9 (the breaks the last model leaves, a warning) runs once after it, over every pair:
    # every consecutive pair is carried here, so it finds none (the name sort and one transfer
    # of the consecutive pairs are its cost).
    left = scorer.breaks_left([view], pairs, inliers)
    seconds = time.perf_counter() - start
    step9 = time.perf_counter() - step9
    # Step 6's check of a round's splits against the next mapping (here the same view): the
    # walk's two halves (few pairs across) and its even and odd images (half the pairs across,
    # a worst case), each as a split the round before took.
    ids = view.image_ids
    halves = (0.5, ids[: num_images // 2].tolist(), ids[num_images // 2 :].tolist(), 0.5)
    alternate = (0.5, ids[0::2].tolist(), ids[1::2].tolist(), 0.5)
    check = time.perf_counter()
    scorer.refuted_splits([view], pairs, inliers, [halves])
    check_halves = time.perf_counter() - check
    check = time.perf_counter()
    scorer.refuted_splits([view], pairs, inliers, [alternate])
    check_alternate = time.perf_counter() - check
    # Step 4's stretch between two capture breaks (break_inliers) is looked for only once a
    # split is taken: here the walk's halves as one taken split. Every consecutive pair is
    # strong and carried by the model (no break): the look is the name sort and one transfer of
    # the consecutive pairs, what a taken split costs it at this size.
    inside = pairs_inside(view, pairs)
    edges = np.array([(x[1], x[2]) for x in inside], dtype=np.int64)
    matches = [inliers[x[0]] for x in inside]
    strength = np.array([len(m) for m in matches], dtype=np.float64)
    half = np.arange(num_images // 2)
    taken = [Split(half, np.arange(num_images // 2, num_images), 0.9, 1, {}, "bench", 0.9, 0, 20)]
    look = time.perf_counter()
    stretches = scorer.break_splits(view, edges, matches, strength, taken)
    look = time.perf_counter() - look
    # Session 29's check, before the first mapping, that the names read as an order of
    # capture (ConflictScorer.capture_order less its read of the names): one pass over every
    # pair and every photo's pairs sorted by inliers. The walk is named in capture order.
    check = time.perf_counter()
    order = capture_order_support(list(view.names), edges, strength)
    check_order = time.perf_counter() - check
    return {
        "search": search,
        "images": num_images,
        "pairs": len(pairs),
        "observations": int(view.obs_point.size),
        "build s": round(built, 1),
        "score s": round(seconds, 1),
        "of it step 8 s": round(step8, 1),
        "of it step 9 s": round(step9, 2),
        "step 6 check s (halves / alternate)": f"{check_halves:.1f} / {check_alternate:.1f}",
        "step 4 stretch look s (halves taken)": round(look, 2),
        "order check s": round(check_order, 2),
        "order trusted": capture_order_holds(*order),
        "peak GiB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
        "splits taken": len(details["splits"]),
        "kept": sum(v == 1.0 for v in p.values()),
        "contradicted": sum(v < scorer.contradicted_share for v in contradicted.values()),
        "stretches": len(stretches),
        "breaks left": len(left),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=10000)
    parser.add_argument("--pairs", type=int, default=1000000)
    parser.add_argument(
        "--baseline",
        action="store_true",
        help="also run each size without the pair cuts, the capture order or the bound",
    )
    parser.add_argument("--child", choices=list(SEARCHES), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.images, args.pairs, args.child)))
        return 0
    rows = []
    searches = list(SEARCHES) if args.baseline else ["default"]
    for images, pairs in ((args.images // 10, args.pairs // 10), (args.images, args.pairs)):
        for search in searches:
            out = subprocess.run(
                [sys.executable, __file__, "--child", search]
                + ["--images", str(images), "--pairs", str(pairs)],
                capture_output=True,
                text=True,
                check=True,
            )
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(json.dumps(rows[-1]), file=sys.stderr)
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(str(row[k]) for k in keys) + " |")
    default = [row for row in rows if row["search"] == "default"]
    ratio = default[1]["score s"] / max(default[0]["score s"], 1e-9)
    print(f"\nscore time ratio (full / tenth): {ratio:.1f}")
    for small, full in zip(rows[: len(searches)], rows[len(searches) :], strict=True):
        if small["search"] != "default":
            print(
                f"default / {small['search']}: "
                f"{default[0]['score s'] / max(small['score s'], 1e-9):.2f} (tenth), "
                f"{default[1]['score s'] / max(full['score s'], 1e-9):.2f} (full)"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
