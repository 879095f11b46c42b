"""The cues of the geometric scorer, each a per-pair array aligned with ``MatchGraph.pair_ids``.

* :func:`unique_track_fraction` — Yan et al. CVPR 2017: an iconic set of images is chosen
  greedily to cover the tracks; a track seen by two iconic images is *confusing*, a track
  covered by exactly one is *unique*; a true pair shares unique tracks (the non-repeated
  context around a repeated structure), a doppelganger pair shares only the repeated structure.
* :func:`neighbourhood_agreement` — graph structure, the image-level form of the
  missing-correspondence argument (Zach et al. CVPR 2008; Cui & Tan ICCV 2015): two images that
  see the same surface also agree on which *other* images they match and how strongly.
* :func:`local_inliers` and :func:`diffuse` — what that agreement is measured on: the view
  graph of *local* support (inliers on tracks no longer than most tracks), compared a few hops
  deep (Wilson & Snavely ICCV 2013 judge repeated structure by its local context the same way).
"""

from __future__ import annotations

import heapq

import numpy as np

from xdg_filter.scorers.tracks import MatchGraph, Tracks


def unique_track_fraction(
    graph: MatchGraph, tracks: Tracks, *, min_track_length: int, alpha: float
) -> tuple[np.ndarray, np.ndarray]:
    """(unique, counted) tracks per pair: its distinct inlier tracks that are unique / long.

    The iconic set maximises Yan's objective ``|T_i \\ C| - alpha |T_i & C|`` greedily (paper
    eq. 2) and stops when no image increases it, as the paper prescribes (the public code
    replaces this with a coverage threshold, which then needs tuning per scene).
    """
    long_track = tracks.length >= min_track_length
    keep = long_track[tracks.obs_track]
    obs_image, obs_track = tracks.obs_image[keep], tracks.obs_track[keep]
    num_images, num_tracks = graph.num_images, tracks.length.size

    # CSR both ways: image -> its tracks (obs are sorted by track, so re-sort by image).
    by_image = np.lexsort((obs_track, obs_image))
    image_tracks = obs_track[by_image]
    image_start = np.searchsorted(obs_image[by_image], np.arange(num_images + 1))
    track_images = obs_image  # already sorted by track
    track_start = np.searchsorted(obs_track, np.arange(num_tracks + 1))

    seen = np.diff(image_start)
    new = seen.copy()  # per image: its tracks not yet covered
    times_covered = np.zeros(num_tracks, dtype=np.int64)  # by how many iconic images

    def gain(i: int) -> float:
        return float(new[i] - alpha * (seen[i] - new[i]))

    # Lazy greedy: gains only fall as coverage grows, so a popped entry whose recomputed
    # gain still tops the heap is the true maximum. Ties go to the lower image row.
    heap = [(-gain(i), i) for i in range(num_images)]
    heapq.heapify(heap)
    while heap:
        stale, i = heapq.heappop(heap)
        current = gain(i)
        if current != -stale:
            heapq.heappush(heap, (-current, i))
            continue
        if current <= 0:
            break
        mine = image_tracks[image_start[i] : image_start[i + 1]]
        fresh = mine[times_covered[mine] == 0]
        times_covered[mine] += 1
        if fresh.size:
            starts, ends = track_start[fresh], track_start[fresh + 1]
            lengths = ends - starts
            index = np.repeat(ends - lengths.cumsum(), lengths) + np.arange(lengths.sum())
            new -= np.bincount(track_images[index], minlength=num_images)

    unique = (times_covered == 1) & long_track
    # Per pair: distinct tracks of its inlier matches (a track counted once per pair).
    key = np.unique(graph.pair_index.astype(np.int64) * num_tracks + tracks.track_of_match)
    pair, track = np.divmod(key, max(num_tracks, 1))
    num_pairs = graph.pair_ids.size
    counted = np.bincount(pair, weights=long_track[track], minlength=num_pairs)
    unique_count = np.bincount(pair, weights=unique[track], minlength=num_pairs)
    return unique_count, counted


def consistent_inliers(graph: MatchGraph, tracks: Tracks) -> np.ndarray:
    """Per pair: inliers whose track is not conflicting (no two keypoints of one image).

    A conflicting track is provably wrong somewhere: matching composed around a cycle lands on
    another keypoint of the image it started from, which is what repeated structure does.
    Such inliers are ambiguous evidence for any pair they belong to, so they do not count.
    """
    clean = ~tracks.conflicting[tracks.track_of_match]
    return np.bincount(graph.pair_index, clean, graph.pair_ids.size)


def local_inliers(graph: MatchGraph, tracks: Tracks, quantile: float, clean: bool) -> np.ndarray:
    """Per pair: inliers on *local* tracks, those no longer than ``quantile`` of all tracks.

    Repeated structure lengthens its tracks: the facade that two copies share is one track
    across the images of both copies, while the context around each copy is seen only by the
    images near it (demo scene: median track length 17 on the facades, 5 on the context).
    A doppelganger pair's inliers lie almost only on such long tracks, so its local support
    is near zero, and so is a true wide-baseline pair's: which of the two a pair is, only the
    graph of local support can tell (:func:`diffuse`). ``clean`` also drops conflicting tracks.
    """
    if tracks.length.size == 0:
        return np.zeros(graph.pair_ids.size)
    limit = np.quantile(tracks.length, quantile)
    local = tracks.length[tracks.track_of_match] <= limit
    if clean:
        local &= ~tracks.conflicting[tracks.track_of_match]
    return np.bincount(graph.pair_index, local, graph.pair_ids.size)


def diffuse(weight: np.ndarray, hops: int) -> np.ndarray:
    """``S + S^2 + ... + S^hops`` for ``S = D^-1/2 W D^-1/2``, with a zero diagonal.

    Row i says how strongly image i reaches every other image in up to ``hops`` steps of the
    (local) view graph. Two images of one copy are a few steps apart along the photos that
    link them through their context, so their rows overlap; a doppelganger pair joins two
    images whose local neighbourhoods lie on two different copies. The symmetric
    normalisation keeps the result symmetric and a well-matched image from dominating.
    Dense (N, N): hops - 1 matrix products (0.6 s each at N = 4,000 on 2 cores).
    """
    degree = weight.sum(axis=1, dtype=np.float64)
    with np.errstate(divide="ignore"):
        scale = np.where(degree > 0, 1.0 / np.sqrt(degree), 0.0).astype(np.float32)
    step = weight * scale[:, None] * scale[None, :]
    power, total = step, step.copy()
    for _ in range(hops - 1):
        power = power @ step
        total += power
    np.fill_diagonal(total, 0.0)
    return total


def view_graph(pair_images: np.ndarray, pair_weight: np.ndarray, num_images: int) -> np.ndarray:
    """Dense symmetric (N, N) float32 pair weights, zero diagonal (N up to a few thousand)."""
    weight = np.zeros((num_images, num_images), dtype=np.float32)
    weight[pair_images[:, 0], pair_images[:, 1]] = pair_weight
    weight[pair_images[:, 1], pair_images[:, 0]] = pair_weight
    return weight


def neighbourhood_agreement(
    weight: np.ndarray, pair_images: np.ndarray, pair_weight: np.ndarray
) -> np.ndarray:
    """Cosine of the two images' rows of the view graph over third images, per pair.

    The row of image i holds its (inlier) weights to every *other* image; pair (i, j) compares
    the rows of i and j over third images k only (its own edge is left out, so a doppelganger
    pair cannot vouch for itself). 0 when either image has no other neighbour.
    """
    a, b = pair_images[:, 0], pair_images[:, 1]
    norm2 = (weight.astype(np.float64) ** 2).sum(axis=1)
    dot = np.zeros(a.size, dtype=np.float64)
    for start in range(0, a.size, 8192):  # chunks: (8192, N) rows, never (pairs, N)
        rows = slice(start, start + 8192)
        dot[rows] = np.einsum("pk,pk->p", weight[a[rows]], weight[b[rows]], dtype=np.float64)
    # The k = i and k = j terms vanish (zero diagonal); remove the pair's own weight from norms.
    w2 = pair_weight.astype(np.float64) ** 2
    na = np.sqrt(np.maximum(norm2[a] - w2, 0.0))
    nb = np.sqrt(np.maximum(norm2[b] - w2, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        cosine = np.where((na > 0) & (nb > 0), dot / (na * nb), 0.0)
    return np.clip(cosine, 0.0, 1.0)


def effective_neighbours(
    weight: np.ndarray, pair_images: np.ndarray, pair_weight: np.ndarray
) -> np.ndarray:
    """Per pair: the smaller effective number of *other* partners of its two images.

    The participation ratio ``(sum w)^2 / sum w^2`` of a row without the pair's own edge:
    k equal partners give k, one dominant partner gives about 1. A cosine over fewer than a
    handful of effective partners is noise, not a neighbourhood.
    """
    a, b = pair_images[:, 0], pair_images[:, 1]
    w = pair_weight.astype(np.float64)
    s1 = weight.sum(axis=1, dtype=np.float64)
    s2 = (weight.astype(np.float64) ** 2).sum(axis=1)

    def ratio(rows):
        rest1, rest2 = s1[rows] - w, s2[rows] - w * w
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rest2 > 0, rest1 * rest1 / rest2, 0.0)

    return np.minimum(ratio(a), ratio(b))


def triangle_evidence(weight: np.ndarray, pair_images: np.ndarray) -> np.ndarray:
    """Per pair: do both images close a triangle of the view graph *without* the other one?

    A neighbourhood can only disagree where neighbourhoods are clustered: in a chain of
    sequential matches (i with i +- 1 only) no pair has a common neighbour, true or not, and
    the cue must stay silent. Triangles through i = (A^3)_ii / 2 for the 0/1 adjacency A;
    those that use the edge (i, j) number (A^2)_ij, the common neighbours.
    """
    adjacency = (weight > 0).astype(np.float32)
    a, b = pair_images[:, 0], pair_images[:, 1]
    common = np.zeros(a.size, dtype=np.float64)
    for start in range(0, a.size, 8192):
        rows = slice(start, start + 8192)
        common[rows] = np.einsum("pk,pk->p", adjacency[a[rows]], adjacency[b[rows]])
    # Every triangle through i uses two of i's edges, so it is counted twice over i's pairs.
    n = weight.shape[0]
    triangles = (np.bincount(a, common, n) + np.bincount(b, common, n)) / 2.0
    return (triangles[a] - common > 0) & (triangles[b] - common > 0)
