"""The conflict scorer: map once, then look for groups of images that contradict each other.

After Heinly, Dunn & Frahm, *Correcting for Duplicate Scene Structure in Sparse 3D
Reconstruction* (ECCV 2014), §3-4. A folded model registers the images of one copy (group B)
on top of the images of the other (group A): both see the duplicated structure, which the
mapper fused, but each group also sees *unique* context (the table round the object, the wall
round a building) that the other group never observes. Projected into the other group's images,
A's unique points land where those images have features and unique points of their own: two
different surfaces claim the same place. A true model has no such place: where two groups of
its images overlap, they observe the same points.

What it reads: the candidates' verified inliers, and one pycolmap incremental mapping of a
*copy* of the database (the user's file is never opened for writing). Then, per model:

1. **Camera graph** over the candidate pairs of registered images, each edge weighted by the
   3D points the pair's inliers share in the model, a point seen by ``n`` images counting
   ``1 / (n - 1)``: long tracks (the duplicated structure, seen by both copies) weigh little,
   the short tracks of the unique context much (Heinly §4.1 weighs by unique points too).
2. **Candidate splits** (Heinly §4.2): the maximum spanning tree of that graph; removing one
   of its ``max_splits`` weakest edges splits the images in two groups. Added to these: the
   part of the tree between two of its ``pair_cuts`` weakest edges (:func:`tree_middle`: one
   half of a ring of views, which hangs on the rest by a weak link at each end), and the
   ``max_splits`` sweep cuts along the graph's spectral order (:func:`spectral_order`), the
   balanced weak cuts a single tree edge misses when a group hangs on by several weak links.
   And the **capture order** (:func:`~xdg_filter.scorers.splits.sequence_sides`): the photos
   in the natural order of their names (the order a camera numbers them), cut where two photos
   taken one after the other match (a candidate pair) but the model uses less than half of
   their inliers; each stretch between two such breaks (up to ``sequence_breaks``, the
   strongest pairs first, and the end of the order unless the last photo and the first are
   a pair the model uses: a ring that closes) is a candidate. A fold of a ring of views
   round a near-symmetric object lays two half rings on each other, held by the doppelganger
   pairs between them, which weigh as much in the camera graph as the true pairs within each:
   no weak cut separates the two layers, but the photos from one seam of the fold to the other
   are one layer, and the seams are where consecutive photos stop being used together. A
   collection in no order gives stretches of unrelated photos, whose conflict stays low.
3. **Conflict of a split** (Heinly §4.3): a point is *unique to A* when only images of group A
   observe it. For every candidate pair (i in A, j in B), i's unique-to-A points are projected
   into j; those inside j, in a grid cell (``cell`` of the image's longer side) where j
   observes points, and not behind them (``occlusion_margin``) are *visible*. The share of
   them that lands in a cell j *owns* — where j observes more points unique to B than points
   both groups observe — is the conflict of that direction (at least ``min_projected``
   visible unique points, else no verdict); the pair's conflict is the mean of its judged
   directions, the split's the share pooled over its judged directions. (Plain occupancy, "j
   observes some unique-to-B point there", saturated on dense real images: the fountain
   control scored 0.92.) **Its bound**: the split's conflict less ``bound_z`` (2) standard
   errors over its judged pairs (:meth:`ConflictScorer.standard_error`). A fold's split is judged
   by dozens of pairs that agree (the folded first models of 139 rendered scenes, duplicates,
   turntable, both boxes and street: the largest conflict 0.56-0.98 over 28-203 pairs, its
   bound at most 0.043 lower); a split of a correct model that reaches a share near a fold's
   does so over a few pairs that disagree (the duplicates' correct models with only their true
   pairs: conflict up to 0.61 over 3-28 pairs, bound at most 0.41). A split that one pair
   alone judges has bound 0: no verdict. (``split_measure="mean"`` has no bound.)
   ``max_view_angle`` (session 18, off by default): count a point as visible in j only where
   j looks at it from at most that many degrees off i's direction (the angle at the point
   between its rays to the two centres; from farther round a surface gives other features).
   Measured at 40 degrees: the splits of correct models fall far lower (the turntable's
   correct model: the largest bound 0.12 against 0.27), folds' hardly move, and
   ``min_conflict`` holds from 0.35 to 0.6 on every sensitivity row (off: 0.45 to 0.6) -- but
   4 of the 31 duplicated scenes repaired stay folded (12, 13, 20, 46; 36 is repaired): their
   later folds show only through pairs that the folded model places 60-140 degrees apart.
   **Its standing** (session 21, ``level_z``): how many of those standard errors the conflict
   stands above the *level* of the search that found it, the median conflict of all its
   candidates (what the splits of this model, or of this side, give anyway). The bound says
   the conflict is large over pairs that agree; the standing, that it stands out of what the
   model's other cuts give. The two fail on different splits (a probe logging every candidate
   of every search of the default's rounds on the table's 181 scenes, session 21): the split
   the first round takes stands 25-670 errors above its level (173 first models), the splits
   of correct models whose bound reaches half of ``min_conflict`` at most 7.2 (one, 10.2, which
   step 6 refutes), while a cut inside one layer of a fold (the plain-table box 0: bound 0.34)
   stands up to 10.6 over many pairs agreeing on a modest conflict -- the bound keeps those.
4. **Recursion**: a split is taken when its bound reaches ``min_conflict`` (0.4) *and* it
   stands ``level_z`` (12) errors above its level; each side is then searched again on its
   own, up to ``max_depth`` levels. With the bound alone (``level_z=None``, sessions 17-20, at
   0.5) the correct models' splits (bounds up to 0.42) and the folds' (the plain-table box's
   from 0.59) leave a window of 0.42-0.59: ``min_conflict`` held from 0.4 to 0.6 and no wider.
   With both, either can move by half without a sensitivity row changing (README). The price:
   the second layer of some duplicated scenes is judged, inside one side, by ten to twenty
   pairs that stand only 5-8 errors above that side's level (duplicates 12, 20, 31, 46 stay
   folded; 54 is repaired). Which split: the
   conflict says *that* two groups contradict each other, less well *where* their boundary
   runs: the images at a fold's seam see little that is unique (an end view filled by the
   duplicated face), so moving them across barely changes it (a duplicates scene: 0.795-0.816
   with the boundary anywhere among four such views). Of the candidate splits within
   ``conflict_window`` (0.06) of the largest conflict (and whose bound reaches it), the
   weakest cut is taken: the lowest conductance of the camera graph (the edge weight across
   over the lighter side's, :func:`~xdg_filter.scorers.splits.conductance`), the principle
   Heinly's candidates come from (the weakest links of the camera graph). A boundary one
   view off removes the strong true pairs among the seam's views, which the next mapping then
   misses; ``conflict_window=0`` takes the largest conflict alone (the first version).
   **A split must keep a pair across it** (``keep_across``): a fold leaves true pairs across
   its split that the folded model could not explain (step 5 keeps them, and they join the
   two groups correctly in the next mapping). A cut through a correctly placed model has none:
   the model used every pair across it, so step 5 would remove them all and the next mapping
   would make two models of one (a duplicates scene: the second round's correct model had a
   split at 0.721 across which all 27 pairs were used, and came out in three models). Such a
   candidate is passed over. The price: a fold whose two groups share no true pair at all is
   left as it is (no mapping could join them correctly either).
   **A stretch between two capture breaks** (``break_inliers``, 100; session 23, the
   default since session 24; :meth:`ConflictScorer.break_splits`): a fold of duplicated
   objects can leave a few photos taken one after the other on the wrong copy *inside* one
   side of the split the search took, where no cut of that side stands ``level_z`` above its
   level. Two photos taken one after the other that match by ``break_inliers`` inliers or more
   but whose inliers the model carries less than ``break_share`` (0.3) of are a *break*
   (measured, every round's model of 20 scenes: all 53 such pairs true, at a seam or at the
   end of such a stretch; none in a correct model). A capture-order stretch between two
   breaks, all on one side, shorter than half the model, is split from the rest of that side
   (step 6 does not check it: it has no conflict of its own).
5. **p(match)**: a candidate pair across a taken split gets ``p = 1 - u``, ``u`` the share of
   its inliers that the folded model fused into one 3D point (a pair the fold used). A pair
   across the split that the model did not use (a true pair at the seam of the fold, whose
   matches the fold could not explain) keeps a high p: it is what lets the re-mapping join the
   two groups correctly. (``pair_rule="conflict"``, p = 1 - the pair's own conflict, removed
   the seam pairs too and left the turntable in two models.) Every other pair gets p = 1, and
   so does every pair the scorer cannot judge (an image not registered, or in another model):
   the scorer keeps what it cannot judge, and ``details`` counts those pairs.
   **Inside the sides**: two images that no taken split separates are placed consistently,
   as far as the split search can tell, so a pair of them whose inliers the model contradicts
   (step 8's transfer test, :meth:`ConflictScorer.contradicted_within`) matched one copy in
   one image to the other copy in the other: it goes in the same round, before the next
   mapping can use it. (The fold's split removes the pairs across it; the doppelganger pairs
   between two images of one side stayed for the next mapping, which could fold again on
   them.) ``contradicted_inside=False`` turns it off. **Neither this nor step 8 cuts a group
   of images off** (``rejoin``, session 22): a pair with a third of its inliers on the other
   copy (a view that sees both boxes) is contradicted by a share that says how mixed it is,
   and where such pairs alone join a stretch of views to the rest (duplicates 28: views
   19-23, held by two pairs of 159-184 inliers, 65-74 % true, and otherwise by pairs of 15-18
   inliers), removing them leaves the next mapping two models. So the images that the pairs
   with at least :data:`~xdg_filter.scorers.consistency.JOIN_INLIERS` inliers join (30:
   pycolmap's ``abs_pose_min_num_inliers``, the fewest through which the mapper registers an
   image) -- after the split's own removals -- stay joined by such pairs: of the contradicted
   pairs that alone join a group, the one whose inliers the model explains most stays
   (:meth:`ConflictScorer.kept_joined`; ``rejoin=False`` turns it off) -- if the model
   explains at least half of its inliers (``JOIN_SHARE``): a pair it mostly contradicts goes,
   joining or not. So at the default ``contradicted_share`` (0.5) the guard never acts; it
   keeps a stricter share from cutting groups off through pairs the model mostly explains
   (duplicates 28 at 0.75: two models without it, repaired with it). Kept for any share, it
   lost duplicates 35 (a pair of 15 % true inliers, share 0.26, alone joined a group inside a
   side; measured on 54 scenes of the table, and stopped there).
6. **Rounds**: the pairs below tau are set aside (DEGENERATE) in the private copy, which is
   mapped again until a round removes nothing and brings nothing back (step 7), at most
   ``max_rounds`` (6) times -- a cap, not a threshold: a fold joined through several groups
   comes apart one layer per round (duplicates seed 0 needed two, duplicates 16 three).
   **Each mapping checks the splits of whole models that the round before took**
   (``verify_splits``, session 20): a fold's two groups, mapped again without the pairs that
   fused them, no longer claim the same places, so their conflict (the same images, every
   candidate pair of them: :meth:`ConflictScorer.refuted_splits`) falls
   -- on the sensitivity rows from 0.66-0.90 to 0.11-0.57 -- or no pair of them sees the
   other's unique points at all. A split through a correctly placed model comes back as
   contradictory as before or more (its pairs across gone, the two groups triangulate what
   they shared apart: 0.47 to 0.93-0.96 on the correct second models of the textured box 0
   and the turntable 0 with ``min_conflict`` 0.25), or its groups come apart in different
   models. Such a split is *refuted*: the round before is judged
   again on its own model, every split as weak as the refuted one (its bound) passed over
   from then on, and mapped again from a fresh copy (up to ``max_retries`` times in all; the
   last round's splits, which no mapping follows, stay unchecked). Measured on every scene of
   the table: it refutes a split in 3 of 181 (duplicates 8, 32 and 36): 36 is repaired (its
   second round's split, 0.79, came back at 0.98), 8 and 32 stay folded; nothing else
   changes (session 21, with ``level_z``: in 8, 31 and 32; 36 is repaired without a retry,
   the split refuted before stood 10.2 errors above its level). Not the splits inside a side
   (``verify_splits="all"`` checks those too): the round removes the pairs across them that
   the model used, and a correct next model then triangulates the context the two groups
   share twice, so their conflict rises for a true sub-split as well (duplicates 31: 0.68 to
   0.91 in a correct model, 46: 0.72 to 0.78); "all" repairs 36 but loses 31 and 46. With the
   bound alone at 0.25 (session 20, a probe on the sensitivity rows) 5 of 11 rows failed with
   the check ("all": 3), 7 without it.
7. **One image folded alone** (:mod:`xdg_filter.scorers.relocalise`), which no split can show
   (a side needs two images, and one image's points are all shared): each image is
   re-localised against the finished model from its pairs' 2D-3D correspondences — every
   candidate pair of it, those an earlier round set aside too (a true pair that a fold's split
   removed is still evidence of where the image belongs); when a pose elsewhere has at least
   ``relocalise_ratio`` times the support of the registered one, the pairs that fit the better
   pose (at least ``contradicted_share`` of their correspondences within its 12 px) stay, and
   come back when set aside (the next round maps a fresh copy without them set aside), and
   its other pairs get ``p = 1 - u`` as across a split (the pairs that placed it go).
   ``relocalise_ratio=None`` turns it off.
8. **What the last model contradicts** (:mod:`xdg_filter.scorers.consistency`): the last
   mapping, once the rounds stop, is the scorer's best view of the scene (but for an image
   the last round found misplaced: no mapping followed, so its pairs keep step 7's verdict).
   For each remaining pair of two images in one model, each inlier whose keypoint in one image
   is a 3D point is
   carried into the other image; the pair's share of those landing within ``transfer_error``
   pixels (4) of the matched keypoint is its p when it is below ``contradicted_share`` (0.5):
   a doppelganger pair the model does not use, which a later mapping could still pick up,
   goes -- but for a pair that alone joins a group of the model's images (``rejoin``, step 5).
   ``transfer_error=None`` turns it off.
9. **What the last model still puts apart** (a warning; no p changes;
   :meth:`ConflictScorer.breaks_left`, session 25): step 4's breaks -- two photos taken one
   after the other that match by ``break_inliers`` inliers or more, of which the last model
   carries under ``break_share`` -- over every candidate pair, those the rounds set aside too.
   Consecutive photos see the same place, so such a pair is true (all 53 measured in session
   23 were), and a model that puts it apart is wrong there. Measured on the last models of
   212 rendered scenes (session 25: the README's scene table and street 3-7): left by 25 of
   the 27 that stay folded or split, and by 2 of the 185 repaired (duplicates 11 and 33: the
   mapping after the edit is correct, though the scorer's own last model puts those two
   photos apart). With step 10 on (the default since session 26; its ends and its measure
   session 27's, its margin and rounds session 28's), 2 of the 7 that stay folded or split
   and 4 of the 205 repaired (session 27's step 10: 4 of 9 and 4 of 203; session 26's: 12
   of 16 and 3 of 196). The summary names the pairs, the JSON lists
   them (``breaks_left``); step 10 acts on them, and step 9 then looks at its model.
10. **Mapping again without what holds a stretch beside a break** (``repair_breaks``,
    session 25, on by default since session 26: :meth:`ConflictScorer.repair_rounds`): where
    step 9 finds breaks, each stretch of the capture order (taken as a ring) from a break
    to the next *seam* on either side -- two photos taken one after the other that are no
    candidate pair, a pair removed, or one the model carries under ``seam_share`` (0.7) of
    -- shorter than half the model is one attempt (at most ``max_retries``): a fresh
    private copy without every pair between the stretch and the rest of its model but the
    breaks at its ends (true, as step 9 says; :meth:`ConflictScorer.stretch_attempt`),
    mapped. The attempt whose models carry the most inliers of photos taken one after the
    other (:meth:`ConflictScorer.consecutive_carried`) is taken if they carry more than
    the last model -- by more than one break's worth, ``break_inliers`` x (1 -
    ``break_share``), 70 at the defaults (:meth:`ConflictScorer.repair_margin`, session
    28) -- leave no more breaks, in no more models, registering no fewer images, and carry
    of the pairs it cut no more than half their inliers more than the last model did
    (``CUT_RETURN``, session 30: a mapping that explains them put the stretch on the other
    copy; :func:`repairs`); its cut pairs get p = 0, its end pairs p = 1. While the models
    taken still leave breaks, a round more starts from them (its stretches end at the
    pairs cut before too), all rounds together within ``max_retries`` attempts
    (:meth:`ConflictScorer.repair_rounds`, session 28): where two stretches are folded
    apart, one mapping puts one right. Consecutive photos
    see the same place: a mapping that puts the stretch where its neighbours are carries
    their inliers, a fold leaves them apart. Since session 27 the seam end of a stretch is
    cut, not kept (where consecutive photos turn from one copy to the other, 35-60 % of
    such a pair's inliers are true, and kept it folded the stretch again), and the attempt
    is judged by what it carries, not by its count of breaks (a mapping that put the
    stretch right could leave a mixed pair at its seam under ``break_share``, a break by
    count). It only runs where step 9 found breaks (2 of the 185 rendered scenes repaired
    without it); it repairs 20 of the 25 folds of the scene table that leave one (the
    README's scene table; docs/conflict-sessions.md, Sessions 25-28).

**Steps 2, 4, 9 and 10 read the capture order only where the names read as one**
(:meth:`ConflictScorer.capture_order`, session 29). Before the first mapping, from the pairs
alone: of the photos next to each other in the natural order of their names, how many are one
of the two strongest pairs (by inliers) of one of them -- photos taken one after the other see
the same place -- against what an order of no meaning gets by chance (the share of all pairs
of two photos that are such a pair). The order is trusted when more than half are, and
``ORDER_Z`` (3) standard deviations more than chance gives
(:func:`~xdg_filter.scorers.splits.capture_order_holds`). Measured on every cached rendered
scene (117) and the three shared real ones: in their order 0.67-1.0 of the neighbours are
such pairs, at least 5.4 standard deviations above chance (the sparse temple ring the least);
with the names shuffled (20 permutations of each) at most 0.33, at most 3.6 above chance.
Why: with the names shuffled, step 9 read two random neighbours that the model puts apart --
most often a doppelganger pair -- as a break, and step 10 kept such pairs as a stretch's ends
and took the mapping that carried them: session 28's version folded all 21 scenes measured so
(turntable 0-4, street 0-2, duplicates 0-9, plain-table box 0-2). Where the order is not
trusted those steps are skipped (the scores are those with ``sequence_breaks=0`` and
``break_inliers=None``) and the summary says so: 13 of the 21 are then repaired (the
turntable and the street all, the duplicated boxes that the camera graph alone repairs).
Where the names are partly in order (30 % shuffled: duplicates 0 and 1 trusted, 21 of 39),
step 10 still kept doppelganger pairs between photos named out of their place as breaks, so
steps 9 and 10 take a break only between two photos that their *other* neighbours by name
place there (:meth:`ConflictScorer.placed`,
:func:`~xdg_filter.scorers.splits.unplaced_neighbours`): all 22 breaks of step 9 on 19
folded scenes in their order are placed; duplicates 0 at 30 % is then correct.

No dense image x image array: edges, tree and conflicts live on the candidate pairs.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xdg_filter.colmap.database import ColmapDatabase
from xdg_filter.errors import MappingError
from xdg_filter.faults import pause_point
from xdg_filter.scorers.base import PairScores, ScoringInputs
from xdg_filter.scorers.consistency import (
    JOIN_INLIERS,
    JOIN_SHARE,
    rejoining,
    transferred_shares,
)
from xdg_filter.scorers.model_view import ModelView, cell_index
from xdg_filter.scorers.relocalise import misplaced_images
from xdg_filter.scorers.splits import (
    candidate_sides,
    capture_order,
    capture_order_holds,
    closes_loop,
    conductance,
    maximum_spanning_tree,
    name_neighbours,
    sequence_breaks,
    sequence_sides,
    spectral_order,
    tree_side,
    unplaced_along,
)

KEEP_THRESHOLD = 0.8  # the pipeline's default tau: a round sets aside what it would remove
LEVEL_Z = 12.0  # step 3: standard errors a split's conflict must stand above its search's level
BREAK_INLIERS = 100  # step 4: inliers of two photos taken one after the other that make a break
# Step 10: a pair of photos taken one after the other that the model carries less of than this
# ends a stretch beside a break (the default of ``seam_share``).
SEAM_SHARE = 0.7
# Step 10: an attempt's mapping may carry at most this share of the inliers of the pairs it
# cut more than the model before did (a rule, like the capture order's majority: measured on
# seven scenes, at most 0.07 more where it put a stretch right; 0.94 more where it folded).
CUT_RETURN = 0.5
MIN_ERROR = 1e-3  # a standard error below this (pairs that all agree) counts as this


BREAKS = "capture breaks"  # a split's source: a stretch between two breaks (step 4)


def deepest_sides(num_images: int, taken: list) -> np.ndarray:
    """Per image row, a label of the deepest side of the splits ``taken`` it lies on (0: on
    none; a parent split comes before its children, whose labels overwrite its own)."""
    side = np.zeros(num_images, dtype=np.int64)
    for number, split in enumerate(taken):
        side[split.group], side[split.other] = 2 * number + 1, 2 * number + 2
    return side


@dataclass(frozen=True)
class Split:
    group: np.ndarray  # image rows of side A (the rest of the searched rows is side B)
    other: np.ndarray
    conflict: float
    num_pairs: int
    pair_conflicts: dict  # edge index -> conflict of that pair under this split
    source: str = "camera graph"  # "capture order" (step 2), or BREAKS (step 4's stretch)
    bound: float | None = None  # the conflict's lower bound over its pairs (``bound_z``)
    depth: int = 0  # 0: a split of a whole model; 1: of one side of such a split; ...
    # How many standard errors (over its pairs) the conflict stands above the level of the
    # search that found it (the median conflict of all its candidates; ``level_z``).
    standing: float | None = None

    @property
    def measure(self) -> float:
        """What ``min_conflict`` (and step 6's bar) is held against: the bound, or the
        conflict where there is none (``bound_z`` None)."""
        return self.conflict if self.bound is None else self.bound


class ConflictScorer:
    """p(match) from conflicting observations between groups of a first reconstruction.

    Settings (see the module docstring): ``min_conflict`` (0.4; on the conflict's bound,
    ``bound_z`` 2 standard errors below it; None: on the conflict itself) and ``level_z``
    (12: standard errors above the search's level; None: the bound alone), ``cell`` (0.05),
    ``min_projected`` (20), ``max_splits`` (64), ``pair_cuts`` (8), ``sequence_breaks`` (8;
    step 2's capture-order candidates, 0 turns them off), ``max_depth`` (4),
    ``conflict_window`` (0.06) and ``keep_across`` (True; step 4),
    ``occlusion_margin`` (1.1), ``max_rounds`` (6), ``relocalise_ratio`` (1.5; step 7),
    ``transfer_error`` (4.0) and ``contradicted_share`` (0.5; step 8, and inside the sides of
    a taken split in every round: ``contradicted_inside``, True; neither cuts a group of images
    off: ``rejoin``, True); ``pair_rule`` ("used";
    "conflict" is the measured alternative); ``max_view_angle`` (None; step 3's measured
    alternative); ``verify_splits`` ("top": the whole models' splits; "all" or None) and
    ``max_retries`` (8; step 6's check of a round's splits against the next mapping);
    ``break_inliers`` (100; None: off) and ``break_share`` (0.3): step 4's stretch between two
    capture breaks (:meth:`break_splits`, session 23; the default since session 24); both
    also name step 9's warning of the breaks the last model leaves (:meth:`breaks_left`);
    ``repair_breaks`` (True since session 26; False: off): step 10's mapping again without
    what holds a stretch beside such a break (:meth:`repaired`, session 25), up to a seam
    (``seam_share``, 0.7).
    ``num_threads`` is pycolmap's for the mappings: 1 (the default) gives the same scores on
    every run; pycolmap's multi-threaded mapper does not (-1: all cores).
    """

    name = "conflict"
    per_pair = False  # judges pairs from one reconstruction of the whole database

    def __init__(
        self,
        *,
        min_conflict: float = 0.4,
        cell: float = 0.05,
        min_projected: int = 20,
        max_splits: int = 64,
        pair_cuts: int = 8,
        max_depth: int = 4,
        conflict_window: float = 0.06,
        occlusion_margin: float = 1.1,
        pair_rule: str = "used",
        split_measure: str = "pooled",
        max_rounds: int = 6,
        relocalise_ratio: float | None = 1.5,
        transfer_error: float | None = 4.0,
        contradicted_share: float = 0.5,
        num_threads: int = 1,
        contradicted_inside: bool = True,
        keep_across: bool = True,
        sequence_breaks: int = 8,
        bound_z: float | None = 2.0,
        max_view_angle: float | None = None,
        verify_splits: str | None = "top",
        max_retries: int = 8,
        level_z: float | None = LEVEL_Z,
        rejoin: bool = True,
        break_inliers: int | None = BREAK_INLIERS,
        break_share: float = 0.3,
        repair_breaks: bool = True,
        seam_share: float = SEAM_SHARE,
    ):
        if not 0.0 < min_conflict < 1.0:
            raise ValueError(f"min_conflict must be in (0, 1), got {min_conflict}")
        if not 0.0 <= conflict_window < 1.0:
            raise ValueError(f"conflict_window must be in [0, 1), got {conflict_window}")
        if not 0.0 < cell <= 1.0:
            raise ValueError(f"cell must be in (0, 1], got {cell}")
        if pair_rule not in ("used", "conflict"):
            raise ValueError(f"pair_rule must be 'used' or 'conflict', got {pair_rule!r}")
        if split_measure not in ("pooled", "mean"):
            raise ValueError(f"split_measure must be 'pooled' or 'mean', got {split_measure!r}")
        if max_rounds < 1:
            raise ValueError(f"max_rounds must be >= 1, got {max_rounds}")
        if relocalise_ratio is not None and relocalise_ratio <= 1.0:
            raise ValueError(f"relocalise_ratio must be > 1 (or None), got {relocalise_ratio}")
        if transfer_error is not None and transfer_error <= 0:
            raise ValueError(f"transfer_error must be > 0 (or None), got {transfer_error}")
        if not 0.0 < contradicted_share <= 1.0:
            raise ValueError(f"contradicted_share must be in (0, 1], got {contradicted_share}")
        if break_inliers is not None and break_inliers < 1:
            raise ValueError(f"break_inliers must be >= 1 (or None), got {break_inliers}")
        if not isinstance(repair_breaks, bool):
            raise ValueError(f"repair_breaks must be True or False, got {repair_breaks!r}")
        if not 0.0 < break_share < 1.0:
            raise ValueError(f"break_share must be in (0, 1), got {break_share}")
        if not 0.0 < seam_share <= 1.0:
            raise ValueError(f"seam_share must be in (0, 1], got {seam_share}")
        if bound_z is not None and bound_z <= 0:
            raise ValueError(f"bound_z must be > 0 (or None), got {bound_z}")
        if max_view_angle is not None and not 0.0 < max_view_angle <= 180.0:
            raise ValueError(f"max_view_angle must be in (0, 180] (or None), got {max_view_angle}")
        if sequence_breaks < 0:
            raise ValueError(f"sequence_breaks must be >= 0, got {sequence_breaks}")
        if verify_splits not in (None, "top", "all"):
            raise ValueError(f"verify_splits must be 'top', 'all' or None, got {verify_splits!r}")
        if level_z is not None and level_z <= 0:
            raise ValueError(f"level_z must be > 0 (or None), got {level_z}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        if num_threads == 0 or num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or >= 1, got {num_threads}")
        self.relocalise_ratio = relocalise_ratio
        self.transfer_error = transfer_error
        self.contradicted_inside = contradicted_inside
        self.keep_across = keep_across
        self.sequence_breaks = sequence_breaks
        self.bound_z = bound_z
        self.level_z = level_z
        self.rejoin = rejoin  # steps 5 and 8 cut no group of images off (see step 5)
        # Step 4's stretch between two capture breaks (session 23; on since session 24):
        # None (off), or the fewest inliers of a break.
        self.break_inliers = break_inliers
        self.break_share = break_share
        # Step 10 (session 25; on by default since session 26): re-map the stretches beside
        # step 9's breaks.
        self.repair_breaks = repair_breaks
        self.seam_share = seam_share  # a consecutive pair carried less than this: a seam
        self.contradicted_share = contradicted_share
        self.pair_rule = pair_rule
        self.split_measure = split_measure
        self.max_rounds = max_rounds
        self.min_conflict = min_conflict
        self.cell = cell
        self.min_projected = min_projected
        self.max_splits = max_splits
        self.pair_cuts = pair_cuts
        self.max_depth = max_depth
        self.conflict_window = conflict_window
        # A projected point deeper than this times the mean depth of what the image observes
        # in that cell is hidden behind it (the far side of an object), not missing from it.
        self.occlusion_margin = occlusion_margin
        # When set, a point i observes counts in j only where j looks at it from at most this
        # many degrees off i's direction (session 18's measured alternative, off by default:
        # see the module docstring, step 3).
        self.max_view_angle = max_view_angle
        self.num_threads = num_threads
        # Step 6's check of a round's splits against the next round's model.
        self.verify_splits = verify_splits
        self.max_retries = max_retries
        # The weakest split a later mapping refuted: no split as weak is taken again (step 6).
        self._bar = 0.0
        # Whether this run's photos are named in an order of capture (:meth:`capture_order`):
        # steps 2, 4, 9 and 10 read that order, and where it is none they are skipped.
        self._in_order = True
        # Image-id pairs of photos next to each other by name that their other neighbours do
        # not place there (:func:`~xdg_filter.scorers.splits.unplaced_neighbours`): no break.
        self._unplaced: set[tuple[int, int]] = set()
        self.note = (
            f"conflicting observations in one first reconstruction (Heinly et al. 2014): "
            f"splits whose conflict is >= {min_conflict:g}"
            + ("" if bound_z is None else f" at {bound_z:g} standard errors below it")
            + (
                ""
                if level_z is None
                else f" and stands {level_z:g} standard errors above the model's other cuts"
            )
            + " are cut; pairs it cannot judge kept"
        )
        self.details: dict = {}

    # -- the protocol -------------------------------------------------------------------------

    def score(self, inputs: ScoringInputs) -> PairScores:
        if not inputs.candidates:
            return PairScores(p_match={})
        start = time.perf_counter()
        with ColmapDatabase.open(inputs.database, writable=False) as db:
            db.check_mappable()  # the mapper would trust a corrupt row's declared size
            inliers = {
                row.pair_id: row.inlier_matches
                for row in db.iter_two_view_geometries([c.pair_id for c in inputs.candidates])
            }
        pairs = [(c.pair_id, c.image_id1, c.image_id2) for c in inputs.candidates]
        p, details = self.score_rounds(inputs.database, inputs.images, pairs, inliers)
        details["seconds"] = round(time.perf_counter() - start, 3)
        details["looked_at"] = looked_at(details, len(pairs))
        self.details = details
        warnings = []
        if outside := details["rounds"][0].get("observations_outside_frame"):
            warnings.append(
                f"{outside} keypoint(s) that the conflict scorer's first model observes lie "
                "outside their camera's width x height (a camera whose size is not its "
                "images', e.g. one camera shared by images of several sizes): the scorer "
                "judged them at the frame's edge; check the cameras table"
            )
        if left := details["breaks_left"]:
            warnings.append(breaks_left_warning(left))
        return PairScores(p_match=p, warnings=warnings)

    # -- the method -----------------------------------------------------------------------------

    def score_rounds(self, database: Path, images: Path | None, pairs, inliers, first=None):
        """Map, score, set the removed pairs aside in a private copy, map again (step 6).

        A fold that joins its copies through several groups is taken apart one layer per
        round; the rounds stop when a round removes nothing (or after ``max_rounds``).
        ``first``: the first round's (models, seconds) when already mapped (a sweep over
        settings maps once).
        """
        from xdg_filter.colmap.sqlite_files import database_stamp

        stamp = database_stamp(Path(database))  # step 10's fresh copies are checked against it
        p = {pid: 1.0 for pid, _, _ in pairs}
        details: dict = {
            "rounds": [],
            "mapping_seconds": 0.0,
            "mapping_threads": self.num_threads,
            "refuted_splits": [],
        }
        self._bar = 0.0
        details["capture_order"], self._unplaced = self.capture_order(database, pairs, inliers)
        self._in_order = details["capture_order"]["trusted"]
        try:
            views, details["mappings"] = self._map_rounds(
                database, images, pairs, inliers, first, p, details
            )
            return self._last_steps(database, images, pairs, inliers, p, views, stamp, details)
        finally:
            self._bar = 0.0  # this run's: a later call starts without it, even after an error
            self._in_order, self._unplaced = True, set()

    def _last_steps(self, database, images, pairs, inliers, p, views, stamp, details):
        """Steps 8-10 on the last round's models ``views``: updates ``p`` and ``details`` and
        returns them."""
        if self.transfer_error is not None:
            # Step 8: the last mapping is the scorer's best view of the scene; a pair most of
            # whose inliers it contradicts goes (p = the share it explains). Not the pairs of
            # an image the last round found misplaced: no mapping followed, this model still
            # holds it at the wrong place, and step 7 has judged its pairs at the better one.
            moved = {m["image_id"] for m in details["rounds"][-1]["misplaced_images"]}
            alive = [
                pair
                for pair in pairs
                if p[pair[0]] >= KEEP_THRESHOLD and pair[1] not in moved and pair[2] not in moved
            ]
            shares = self.contradicted(views, alive, inliers)
            below = min(self.contradicted_share, KEEP_THRESHOLD)
            removed = {pid: v for pid, v in shares.items() if v < below}
            back = self.rejoined(views, alive, inliers, removed) if self.rejoin else set()
            for pid, v in shares.items():
                if v < self.contradicted_share and pid not in back:
                    p[pid] = min(p[pid], v)
            details["contradicted"] = len(removed) - len(back)  # now removed
            details["rejoined"] = len(back)
        # Step 9: what the last model still puts apart (a warning; no p changes).
        details["breaks_left"] = self.breaks_left(views, pairs, inliers)
        if self.repair_breaks and details["breaks_left"] and self.transfer_error is not None:
            # Step 10: a mapping without the pairs that hold a stretch beside a break, again
            # from the mapping taken while that leaves breaks.
            views = self.repair_rounds(database, images, pairs, inliers, p, views, stamp, details)
        last = details["rounds"][0]
        details["pairs_judged"] = last["pairs_judged"]
        details["pairs_not_judged_kept"] = last["pairs_not_judged_kept"]
        details["mapping_seconds"] = round(details["mapping_seconds"], 3)
        return p, details

    def capture_order(self, database: Path, pairs, inliers) -> tuple[dict, set]:
        """Whether the photos of ``pairs`` are named in an order of capture, as a record
        (:func:`~xdg_filter.scorers.splits.capture_order_support`): of the photos next to
        each other in the natural order of their names, how many are one of the two strongest
        pairs of one of them (``held`` of ``pairs``), what an order of no meaning gets
        (``chance``, a share), and whether the order is trusted
        (:func:`~xdg_filter.scorers.splits.capture_order_holds`). Steps 2, 4, 9 and 10 read
        the capture order; where it is not trusted they are skipped (session 29: with the
        names shuffled, step 10 kept doppelganger pairs as the ends of a stretch and session
        28's version folded all 21 scenes measured so). And the image-id pairs of photos next
        to each other by name that their other neighbours do not place there
        (:func:`~xdg_filter.scorers.splits.unplaced_neighbours`; no break of steps 9 and 10,
        :meth:`placed`). Both from one pass over the pairs."""
        with ColmapDatabase.open(database, writable=False) as db:
            names = db.image_names()
        ids = sorted({int(i) for _, a, b in pairs for i in (a, b)})
        row = {image_id: k for k, image_id in enumerate(ids)}
        edges = np.array([(row[a], row[b]) for _, a, b in pairs], dtype=np.int64)
        strength = [0 if (m := inliers.get(pid)) is None else len(m) for pid, _, _ in pairs]
        order, strong, chance = name_neighbours(
            [names.get(i, str(i)) for i in ids], edges, strength
        )
        held, tested = sum(strong), len(strong)
        record = {
            "held": held,
            "pairs": tested,
            "chance": round(chance, 3),
            "trusted": capture_order_holds(held, tested, chance),
        }
        return record, {(ids[a], ids[b]) for a, b in unplaced_along(order, strong)}

    def _map_rounds(self, database, images, pairs, inliers, first, p, details):
        """Steps 6-7's loop: map, score, set aside, map again; updates ``p`` and ``details``
        in place and returns the last round's models and how many mappings it took."""
        num_images = len({i for _, a, b in pairs for i in (a, b)})  # for the progress bar
        previous = None  # the last round scored: its model, p before it, the splits it took
        with tempfile.TemporaryDirectory(prefix="xdg-conflict-") as scratch:
            copy = Path(scratch) / "database.db"
            from xdg_filter.colmap.mapping import copy_database
            from xdg_filter.colmap.sqlite_files import check_database_unchanged, database_stamp

            copy_database(Path(database), copy)  # our sqlite connection is closed again here
            stamp = database_stamp(Path(database))
            mappings = retries = 0
            while True:
                if mappings == 0 and first is not None:
                    models, seconds = first
                else:
                    output = Path(scratch) / f"s{mappings}"
                    models, seconds = map_copy(database, copy, images, output, self, num_images)
                mappings += 1
                details["mapping_seconds"] += seconds
                views = [
                    m if isinstance(m, ModelView) else ModelView.from_reconstruction(m)
                    for m in models
                ]
                rolled_back = False
                if previous is not None and previous["taken"] and retries < self.max_retries:
                    wrong = self.refuted_splits(views, pairs, inliers, previous["taken"])
                    if wrong:
                        # Step 6's check: this mapping did not resolve what those splits
                        # claimed. The round before is judged again on its own model, every
                        # split as weak as the weakest of them passed over (its state is
                        # restored: a fresh copy below).
                        retries += 1
                        details["refuted_splits"] += [record for _, record in wrong]
                        self._bar = max(self._bar, min(measure for measure, _ in wrong))
                        views = previous["views"]
                        p.clear()  # the caller's dict: restored in place
                        p.update(previous["p"])
                        details["rounds"].pop()
                        rolled_back = True
                before = dict(p)
                alive = [pair for pair in pairs if p[pair[0]] >= KEEP_THRESHOLD]
                aside = [pair for pair in pairs if p[pair[0]] < KEEP_THRESHOLD]
                scores, found = self.score_models(views, alive, inliers, aside)
                restored = found.pop("restored_pair_ids", [])
                taken = found.pop("taken_groups", [])
                newly = [pid for pid, v in scores.items() if v < KEEP_THRESHOLD]
                for pid, v in scores.items():
                    p[pid] = min(p[pid], v)
                for pid in restored:  # set aside by an earlier round, true pairs after all
                    p[pid] = 1.0
                details["rounds"].append(
                    {**found, "removed": len(newly), "restored": len(restored)}
                )
                checked = taken if self.verify_splits else []
                previous = {"views": views, "p": before, "taken": checked}
                if not newly and not restored:
                    break  # (after a roll-back: ``views`` is the model of this very state)
                if len(details["rounds"]) >= self.max_rounds:
                    break
                if restored or rolled_back:
                    # A fresh copy: the set-aside pairs' geometries are gone in ours.
                    copy_database(Path(database), copy)
                    # The same state as first copied, or the rounds would mix two.
                    check_database_unchanged(
                        Path(database), stamp, "the conflict scorer mapped its private copies"
                    )
                    newly = [pid for pid, _, _ in pairs if p[pid] < KEEP_THRESHOLD]
                set_aside(copy, newly)
                pause_point("conflict-next-round")  # a test interrupts here: a copy edited
        return views, mappings

    def score_models(
        self, models, pairs, inliers, set_aside_pairs=()
    ) -> tuple[dict[int, float], dict]:
        """p(match) for ``pairs`` [(pair_id, image_id1, image_id2)] given pycolmap models (or
        :class:`ModelView` s). ``set_aside_pairs``: the pairs an earlier round removed; only
        step 7 reads them (evidence of where an image belongs), and ``details`` lists in
        ``restored_pair_ids`` those of them that fit a misplaced image's better pose."""
        p = {pid: 1.0 for pid, _, _ in pairs}
        judged, splits_taken, relocated, inside_removed, rejoined = set(), [], [], 0, 0
        taken_groups = []  # (measure, image ids of one side, of the other, conflict): step 6
        restored: set[int] = set()
        outside = 0
        for rec in models:
            view = rec if isinstance(rec, ModelView) else ModelView.from_reconstruction(rec)
            self._cache: dict = {}
            outside += int(view.outside_frame().sum())
            inside = pairs_inside(view, pairs)
            if not inside:
                continue
            judged.update(x[0] for x in inside)  # a pair in two models is one pair
            pair_ids = np.array([x[0] for x in inside], dtype=np.int64)
            edges = np.array([(x[1], x[2]) for x in inside], dtype=np.int64).reshape(-1, 2)
            matches = [inliers.get(int(q)) for q in pair_ids]  # per edge, for every step
            used, weight = self.pair_usage(view, edges, matches)
            inlier_counts = np.array([0 if m is None else len(m) for m in matches], np.float64)
            taken = self.find_splits(
                view, edges, weight, np.arange(view.num_images), 0, used, inlier_counts
            )
            taken += self.break_splits(view, edges, matches, inlier_counts, taken)
            for split in taken:
                checkable = split.source != BREAKS  # its claim is its breaks, not a conflict
                if checkable and (
                    self.verify_splits == "all" or (self.verify_splits and split.depth == 0)
                ):
                    ids = split_ids(view, split.group, split.other)
                    taken_groups.append((split.measure, *ids, split.conflict))
                across, values = self.across_scores(view, edges, split, used)
                for k, value in zip(across.tolist(), values.tolist(), strict=True):
                    p[int(pair_ids[k])] = min(p[int(pair_ids[k])], value)
                splits_taken.append(
                    {
                        "images": [len(split.group), len(split.other)],
                        "source": split.source,
                        "conflict": round(split.conflict, 3),
                        **({} if split.bound is None else {"bound": round(split.bound, 3)}),
                        **(
                            {} if split.standing is None else {"standing": round(split.standing, 1)}
                        ),
                        "pairs_across": len(across),
                        "kept_across": int(np.sum(values >= KEEP_THRESHOLD)),
                    }
                )
            if taken and self.contradicted_inside and self.transfer_error is not None:
                # Inside the sides (step 5): pairs of two consistently placed images.
                found = self.contradicted_within(view, edges, matches, taken)
                if self.rejoin and any(JOIN_SHARE <= v < KEEP_THRESHOLD for _, v in found):
                    # Not where it would cut a side apart: the pairs across the taken splits
                    # are meant to go, the ones inside a side not to leave a group unjoined.
                    alive = np.array([p[int(q)] >= KEEP_THRESHOLD for q in pair_ids], dtype=bool)
                    below = {k: v for k, v in found if v < KEEP_THRESHOLD}
                    back = set(self.kept_joined(view, edges, inlier_counts, alive, below))
                    rejoined += len(back)
                    found = [(k, v) for k, v in found if k not in back]
                for k, value in found:
                    p[int(pair_ids[k])] = min(p[int(pair_ids[k])], value)
                inside_removed += sum(value < KEEP_THRESHOLD for _, value in found)
            if self.relocalise_ratio is None:
                continue
            # Step 7 reads every pair of the model's images, the set-aside ones too (edges
            # from len(inside) on: they have no p of this round, only a way back).
            aside = pairs_inside(view, set_aside_pairs)
            every_ids = [x[0] for x in inside + aside]
            every_edges = np.concatenate(
                [edges, np.array([(x[1], x[2]) for x in aside], dtype=np.int64).reshape(-1, 2)]
            )
            every_matches = matches + [inliers.get(int(x[0])) for x in aside]
            for found in misplaced_images(
                view,
                every_edges,
                every_matches,
                self.relocalise_ratio,
                fit_share=self.contradicted_share,
            ):
                # One image folded alone (step 7): the pairs that hold it at its better place
                # stay (or come back), the others go as across a split of its own.
                back = 0
                for k, fits in zip(found.edges.tolist(), found.fits.tolist(), strict=True):
                    pid = int(every_ids[k])
                    if k >= len(inside):  # set aside by an earlier round
                        if fits:
                            restored.add(pid)
                            back += 1
                    elif fits:
                        p[pid] = 1.0
                    else:
                        p[pid] = min(p[pid], float(1.0 - used[k]))
                relocated.append(
                    {
                        "image_id": int(view.image_ids[found.row]),
                        "support": found.support,
                        "elsewhere": found.elsewhere,
                        "pairs": len(found.edges),
                        "pairs_fitting": int(found.fits.sum()),
                        "pairs_restored": back,
                    }
                )
        details = {
            "models": len(models),
            "pairs_judged": len(judged),
            "pairs_not_judged_kept": len(pairs) - len(judged),
            "splits": splits_taken,
            "misplaced_images": relocated,
            "contradicted_inside": inside_removed,
            "rejoined": rejoined,
            "restored_pair_ids": sorted(restored),
            "observations_outside_frame": outside,
            "taken_groups": taken_groups,
        }
        return p, details

    def refuted_splits(self, views: list[ModelView], pairs, inliers, taken) -> list:
        """Step 6's check of the splits ``taken`` by the round before (measure -- the bound,
        or the conflict where ``bound_z`` is None --, image ids of one side, of the other,
        conflict) against this round's models: (measure, record) of those the mapping
        without their pairs did not resolve. A fold's groups, mapped again
        without the pairs that fused them, no longer claim the same places: their conflict
        (the same two groups of images, every candidate pair of them) falls, or no pair of
        them sees the other's unique points at all. A split of a correctly placed model
        comes back as contradictory as before or more (its pairs across gone, the two
        groups triangulate the points they shared apart), or its groups come apart in
        different models: refuted."""
        rows = [{int(i): k for k, i in enumerate(v.image_ids.tolist())} for v in views]
        edges, caches = {}, {}  # per model, built once for all the splits checked in it
        wrong = []
        for measure, ids_a, ids_b, conflict in taken:
            best = None
            for n, row in enumerate(rows):
                a = np.array([row[i] for i in ids_a if i in row], dtype=np.int64)
                b = np.array([row[i] for i in ids_b if i in row], dtype=np.int64)
                if len(a) >= 2 and len(b) >= 2 and (best is None or len(a) + len(b) > best[0]):
                    best = (len(a) + len(b), n, a, b)
            record = {"images": [len(ids_a), len(ids_b)], "conflict": round(conflict, 3)}
            if best is None:  # apart: in different models, or not registered again
                wrong.append((measure, {**record, "after": None}))
                continue
            _, n, a, b = best
            if n not in edges:
                inside = pairs_inside(views[n], pairs)
                edges[n] = np.array([(x[1], x[2]) for x in inside], dtype=np.int64).reshape(-1, 2)
            self._cache = caches.setdefault(n, {})  # split_conflict's, valid for one model
            after, per_pair, _, _ = self.split_conflict(views[n], edges[n], a, b)
            if per_pair and after >= conflict:
                wrong.append((measure, {**record, "after": round(after, 3)}))
        return wrong

    def break_splits(self, view: ModelView, edges, matches: list, strength, taken) -> list:
        """Step 4's stretch splits (``break_inliers``; none when it is None, nothing was taken
        or the names are in no order of capture, :meth:`capture_order`): two photos taken one
        after the other (capture order) that match by at least ``break_inliers`` inliers but
        whose inliers the model carries less than ``break_share`` of (step 8's transfer) are a
        *break*. Measured (session 23, every round's model of 20 scenes): all 53 such pairs
        were true pairs, at a fold's seam or at the boundary of a stretch misplaced inside one
        side of it; no correct model had one. A stretch of the capture order between two
        breaks inside one side of the taken splits (both breaks' images and the stretch on
        that side, the stretch shorter than half the model) is split from the rest of its
        side: its explained pairs across go, the breaks stay (step 5's rule), and step 5 no
        longer sees the breaks as contradicted inside a side."""
        off = self.break_inliers is None or self.transfer_error is None or not self._in_order
        if off or not taken or view.names is None:
            return []
        (order, position), strong = consecutive_pairs(view, edges, strength, self.break_inliers)
        if len(strong) < 2:
            return []
        side = deepest_sides(view.num_images, taken)
        shares = transferred_shares(
            view, edges[strong], [matches[k] for k in strong], self.transfer_error
        )
        breaks = sorted(
            int(position[edges[k]].min())  # the break lies after this place in the order
            for k, share in zip(strong.tolist(), shares.tolist(), strict=True)
            if share < self.break_share and side[edges[k, 0]] == side[edges[k, 1]]
        )  # (NaN: too few inliers on 3D points to tell, no break)
        sides = {frozenset(s.group.tolist()) for s in taken}
        sides |= {frozenset(s.other.tolist()) for s in taken}
        found = []
        for first, last in zip(breaks, breaks[1:], strict=False):
            stretch = order[first + 1 : last + 1]
            if len(set(side[order[first : last + 2]].tolist())) != 1:
                continue  # the stretch or a break's images on two sides of a taken split
            if not 2 <= len(stretch) < view.num_images / 2 or frozenset(stretch.tolist()) in sides:
                continue
            rest = np.setdiff1d(np.flatnonzero(side == side[stretch[0]]), stretch)
            found.append(Split(stretch, rest, 0.0, 0, {}, BREAKS, None, 1, None))
        return found

    def contradicted_within(self, view: ModelView, edges, matches: list, taken: list[Split]):
        """(edge index, p) of the pairs inside one side of every split in ``taken`` whose
        transferred share (step 8) is below ``contradicted_share``: p is that share.
        ``matches``: each edge's inlier matches."""
        side = deepest_sides(view.num_images, taken)
        within = np.flatnonzero(side[edges[:, 0]] == side[edges[:, 1]])
        if len(within) == 0:
            return []
        shares = transferred_shares(
            view, edges[within], [matches[k] for k in within], self.transfer_error
        )
        return [
            (int(k), float(v))
            for k, v in zip(within.tolist(), shares.tolist(), strict=True)
            if v < self.contradicted_share  # NaN (too few inliers on 3D points) is False
        ]

    def contradicted(self, views: list[ModelView], pairs, inliers) -> dict[int, float]:
        """Step 8: per pair of two images in one model, the share of its inliers the model
        carries from one image to the other
        (:func:`~xdg_filter.scorers.consistency.transferred_shares`)."""
        shares: dict[int, float] = {}
        for view in views:
            inside = pairs_inside(view, pairs)
            if not inside:
                continue
            edges = np.array([(a, b) for _, a, b in inside], dtype=np.int64)
            found = transferred_shares(
                view, edges, [inliers.get(pid) for pid, _, _ in inside], self.transfer_error
            )
            for (pid, _, _), share in zip(inside, found.tolist(), strict=True):
                if share == share:  # NaN: too few inliers on 3D points to judge
                    shares[pid] = share
        return shares

    def repair_rounds(self, database, images, pairs, inliers, p, views, stamp, details):
        """Step 10's rounds (:meth:`repaired`): each maps the stretches beside the breaks of
        the models the round before took, until one takes none, no break is left, or
        ``max_retries`` attempts are mapped in all (a round after the first with no stretch
        to map is not recorded). Two stretches folded apart each need
        their own cut, and one mapping puts one right: the next starts from it (duplicates
        17 and 71, session 28). Updates ``p`` and ``details`` (``break_repair``: the margin
        and each round's record; ``breaks_left``: the last models'); returns the last
        models."""
        record = {"margin": round(self.repair_margin(), 1), "rounds": []}
        details["break_repair"] = record
        budget, carried = self.max_retries, None  # (None: the first round measures it)
        while details["breaks_left"] and budget > 0:
            taken, done = self.repaired(
                database, images, pairs, inliers, p, views, stamp, details, budget, carried
            )
            if record["rounds"] and not done["attempts"]:
                break  # (no stretch beside the breaks the last round left: no round more)
            record["rounds"].append(done)
            budget -= len(done["attempts"])
            if taken is None:
                break
            views, details["breaks_left"], carried = taken  # as the round judged them
        return views

    def repaired(
        self, database, images, pairs, inliers, p, views, stamp, details, budget=None, carried=None
    ):
        """One round of step 10 (``repair_breaks``): for each stretch beside a break of the
        last model (:meth:`repair_stretches`, at most ``budget`` of them, else
        ``max_retries``), a fresh private copy without every pair between the stretch and the
        rest of its model but the breaks at its ends (:meth:`stretch_attempt`), mapped. The
        attempt whose models carry the most of the inliers of photos taken one after the
        other (:meth:`consecutive_carried`) is taken if they carry more than the last model by
        more than :meth:`repair_margin`, leave no more breaks (``details["breaks_left"]``,
        step 9), in no more models, registering no fewer images, carrying of the pairs it
        cut at most half their inliers more than the last model (:func:`repairs`): its cut
        pairs get p = 0, its end pairs p = 1 (updates ``p`` in place). ``carried``: what
        ``views`` carry, when known (the round before's measure of them; else measured here).
        Returns (None when no attempt is taken, else the models taken with their breaks and
        what they carry, from the one transfer that judged them; the round's record: what the
        last model carried, each attempt, the one taken). Counts its mappings and their
        seconds in ``details``."""
        from xdg_filter.colmap.mapping import copy_database
        from xdg_filter.colmap.sqlite_files import check_database_unchanged

        before = (
            len(details["breaks_left"]),
            len(views),
            sum(v.num_images for v in views),
            self.consecutive_carried(views, pairs, inliers) if carried is None else carried,
        )
        margin = self.repair_margin()
        removed = {pid for pid, v in p.items() if v < KEEP_THRESHOLD}
        stretches = [
            (view, stretch)
            for view in views
            for stretch in self.repair_stretches(view, pairs, inliers, p)
        ][: self.max_retries if budget is None else budget]
        trials = [
            self.stretch_attempt(view, stretch, pairs, inliers) for view, stretch in stretches
        ]
        num_images = sum(v.num_images for v in views)  # for the progress bar
        record, best = [], None
        with tempfile.TemporaryDirectory(prefix="xdg-conflict-repair-") as scratch:
            for number, (names, cut, ends) in enumerate(trials):
                copy = Path(scratch) / f"attempt{number}.db"
                copy_database(Path(database), copy)
                check_database_unchanged(
                    Path(database), stamp, "the conflict scorer mapped its private copies"
                )
                set_aside(copy, sorted((removed | cut) - ends))
                output = Path(scratch) / f"m{number}"
                models, seconds = map_copy(database, copy, images, output, self, num_images)
                details["mapping_seconds"] += seconds
                details["mappings"] += 1
                after = [ModelView.from_reconstruction(m) for m in models]
                left, carried = self.breaks_and_carried(after, pairs, inliers, 1)
                shape = (len(left), len(after), sum(v.num_images for v in after), carried)
                returned = (  # of the cut pairs' inliers: carried before, after, in all
                    self.pairs_carried(views, pairs, inliers, cut),
                    self.pairs_carried(after, pairs, inliers, cut),
                    sum(len(inliers.get(pid, ())) for pid in cut),
                )
                record.append(
                    {
                        "images": [names[0], names[-1], len(names)],
                        "pairs_cut": len(cut),
                        "ends_kept": len(ends),
                        "breaks_left": shape[0],
                        "models": shape[1],
                        "registered": shape[2],
                        "carried": round(shape[3], 1),
                        "cut_carried": [round(returned[0], 1), round(returned[1], 1), returned[2]],
                    }
                )
                if repairs(before, shape, margin, returned) and (
                    best is None or shape[3] > best[3][2]
                ):
                    best = (number, cut, ends, (after, left, shape[3]))
        done = {
            "carried_before": round(before[3], 1),
            "attempts": record,
            "taken": None if best is None else best[0],
        }
        if best is None:
            return None, done
        _, cut, ends, taken = best
        for pid in cut:
            p[pid] = 0.0
        for pid in ends:
            p[pid] = 1.0
        return taken, done

    def repair_margin(self) -> float:
        """How many more inliers of consecutive photos than the last model step 10's attempt
        must carry: one break's worth, ``break_inliers`` x (1 - ``break_share``) -- what
        putting right the weakest break there can be carries more at the least (70 at the
        defaults). A mapping that carries less more than that has put no break right; it
        moved a mixed pair's share (duplicates 16 at ``break_share`` 0.45 took one carrying
        32 more, and folded; session 28). 0 when breaks are off."""
        if self.break_inliers is None:
            return 0.0
        return self.break_inliers * (1.0 - self.break_share)

    def stretch_attempt(self, view: ModelView, stretch: np.ndarray, pairs, inliers):
        """Step 10's attempt for ``stretch`` (rows of ``view``): (its image names in capture
        order, the candidate pairs between it and the rest of the model to set aside, those
        among them that stay). Of the pairs of photos taken one after the other at its ends
        (:func:`stretch_cut`), only those the model carries under ``break_share`` of stay: a
        break, which step 9 found true. The other end is a seam, where the model carries
        between that and ``seam_share`` of the pair: there consecutive photos often turn from
        one copy to the other (on the duplicated scenes, 35-60 % of such a pair's inliers
        true), and kept, it folds the stretch again (session 27)."""
        names, cut, ends = stretch_cut(view, stretch, pairs)
        if not ends:
            return names, cut, ends
        rows = {pid: (a, b) for pid, a, b in pairs_inside(view, pairs)}
        listed = sorted(ends)
        shares = transferred_shares(
            view,
            np.array([rows[pid] for pid in listed], dtype=np.int64),
            [inliers.get(pid) for pid in listed],
            self.transfer_error,
        )
        # (NaN: too few of its inliers on 3D points to tell: it stays, as every end did before)
        carried = {
            pid
            for pid, share in zip(listed, shares.tolist(), strict=True)
            if share >= self.break_share
        }
        return names, cut | carried, ends - carried

    def repair_stretches(self, view: ModelView, pairs, inliers, p) -> list[np.ndarray]:
        """Step 10's candidates in one model (rows): for each break (step 9's, the capture
        order taken as a ring here), the stretch of photos on either side of it up to the
        next *seam* -- two photos taken one after the other that are no candidate pair, or a
        pair removed (p below tau), or one the model carries under ``seam_share`` of --
        when it holds fewer than half the model's images. Each stretch once, in order; none
        where the names are in no order of capture (:meth:`capture_order`)."""
        if view.names is None or self.break_inliers is None or not self._in_order:
            return []
        n = view.num_images
        order, position = capture_places(view)
        place = {}  # place k of the ring: the photos order[k], order[k + 1 mod n]
        for pid, a, b in pairs_inside(view, pairs):
            low, high = sorted((int(position[a]), int(position[b])))
            if high - low == 1:
                place[low] = (pid, a, b)
            elif (low, high) == (0, n - 1) and n > 2:
                place[n - 1] = (pid, a, b)
        if not place:
            return []
        keys = sorted(place)
        edges = np.array([place[k][1:] for k in keys], dtype=np.int64)
        shares = transferred_shares(
            view, edges, [inliers.get(place[k][0]) for k in keys], self.transfer_error
        )
        share = dict(zip(keys, shares.tolist(), strict=True))
        seams = [
            k
            for k in range(n)
            if k not in place or p[place[k][0]] < KEEP_THRESHOLD or share[k] < self.seam_share
        ]  # (NaN: too few inliers on 3D points to tell, no seam)
        strong = {k for k in place if len(inliers.get(place[k][0], ())) >= self.break_inliers}
        found: list[np.ndarray] = []
        breaks = (
            k
            for k in range(n)
            if k in strong and share[k] < self.break_share and self.placed(view, *place[k][1:])
        )
        for b in breaks:
            others = [k for k in seams if k != b]
            if not others:
                continue
            after = min(others, key=lambda k: (k - b) % n)
            before = min(others, key=lambda k: (b - k) % n)
            for start, length in ((before + 1, (b - before) % n), (b + 1, (after - b) % n)):
                rows = np.sort(order[(start + np.arange(length)) % n])
                if 1 <= length < n / 2 and not any(np.array_equal(rows, f) for f in found):
                    found.append(rows)
        return found

    def placed(self, view: ModelView, a: int, b: int) -> bool:
        """Whether rows ``a`` and ``b`` of ``view``, two photos next to each other by name,
        are each placed there by their other neighbour (this run's
        :func:`~xdg_filter.scorers.splits.unplaced_neighbours`; every pair when not known):
        only such a pair can be a break of steps 9 and 10. With 30 % of the names shuffled,
        step 10 kept doppelganger pairs between photos named out of their place as breaks
        and folded duplicates 0 and 1 (session 29)."""
        i, j = int(view.image_ids[a]), int(view.image_ids[b])
        return (min(i, j), max(i, j)) not in self._unplaced

    def pairs_carried(self, views: list[ModelView], pairs, inliers, wanted) -> float:
        """The inliers of the candidate pairs ``wanted`` (pair ids) that ``views`` carry:
        step 8's transfer (:meth:`contradicted`), each pair's inliers times its share, over
        the pairs with both images in one model (none where too few are on 3D points, or the
        rule is off)."""
        if self.transfer_error is None or not wanted:
            return 0.0
        shares = self.contradicted(views, [x for x in pairs if x[0] in wanted], inliers)
        return float(sum(len(inliers.get(pid, ())) * share for pid, share in shares.items()))

    def breaks_left(self, views: list[ModelView], pairs, inliers) -> list[dict]:
        """Step 9: the breaks of the last mapping's models -- two photos taken one after the
        other (capture order) that match by at least ``break_inliers`` inliers but of whose
        inliers the model carries less than ``break_share`` (step 4's break) -- over *every*
        candidate pair, those the rounds set aside too: a true pair that the model puts apart
        (the breaks measured were all true pairs), where the model may still be folded.
        Largest first; none when ``break_inliers`` or ``transfer_error`` is None, or the names
        are in no order of capture (:meth:`capture_order`)."""
        if self.break_inliers is None or self.transfer_error is None or not self._in_order:
            return []
        return self.breaks_and_carried(views, pairs, inliers, self.break_inliers)[0]

    def consecutive_carried(self, views: list[ModelView], pairs, inliers) -> float:
        """Step 10's measure of a mapping: of every candidate pair of two photos taken one
        after the other, in one of its models, the inliers the model carries (step 8's
        transfer: inliers times the share; none where too few are on 3D points), summed.
        Consecutive photos see the same place, so the model that places them where they were
        carries most of them: a break (step 9) is such a pair it carries little of, and where a
        pair turns from one copy to the other, the true model carries the true share of it and
        a fold the rest. A count of breaks does not see a mapping that puts one stretch right
        but leaves a break where such a mixed pair turns (duplicates 1, session 27)."""
        if self.transfer_error is None:
            return 0.0
        return self.breaks_and_carried(views, pairs, inliers, 1)[1]

    def breaks_and_carried(self, views: list[ModelView], pairs, inliers, min_inliers: int):
        """(step 9's breaks, largest first; the inliers carried of the consecutive pairs with
        at least ``min_inliers``) of one mapping, from one transfer of its consecutive pairs:
        step 10 judges each attempt by both, and each image's keypoints are read once."""
        found, carried = [], 0.0
        for view, pid, a, b, count, share in self.consecutive_shares(
            views, pairs, inliers, min_inliers
        ):
            if share == share:  # (NaN: too few inliers on 3D points: not judged, no break)
                carried += count * share
            strong = self.break_inliers is not None and count >= self.break_inliers
            if strong and share < self.break_share and self.placed(view, a, b):
                found.append(
                    {
                        "image1": view.names[a],
                        "image2": view.names[b],
                        "pair_id": pid,
                        "inliers": count,
                        "carried": round(share, 3),
                    }
                )
        return sorted(found, key=lambda b: (-b["inliers"], b["pair_id"])), float(carried)

    def consecutive_shares(self, views: list[ModelView], pairs, inliers, min_inliers: int):
        """(view, pair id, row taken first, row taken next, inliers, share the model carries)
        for every candidate pair with at least ``min_inliers`` inliers of two photos taken one
        after the other (capture order, not cyclic) inside one of ``views``' models."""
        for view in views:
            if view.names is None:
                continue
            inside = pairs_inside(view, pairs)
            if not inside:
                continue
            edges = np.array([(a, b) for _, a, b in inside], dtype=np.int64)
            counts = np.array(
                [0 if (m := inliers.get(q)) is None else len(m) for q, _, _ in inside]
            )
            (_, position), strong = consecutive_pairs(view, edges, counts, min_inliers)
            shares = transferred_shares(
                view,
                edges[strong],
                [inliers.get(inside[k][0]) for k in strong],
                self.transfer_error,
            )
            for k, share in zip(strong.tolist(), shares.tolist(), strict=True):
                a, b = sorted(edges[k].tolist(), key=lambda r: position[r])  # as taken
                yield view, int(inside[k][0]), a, b, int(counts[k]), float(share)

    def rejoined(self, views: list[ModelView], pairs, inliers, removed: dict) -> set[int]:
        """Step 8's guard: of the ``removed`` pairs (pair id -> transferred share), those that
        stay so that step 8 cuts no model of the last mapping apart (:meth:`kept_joined`)."""
        back: set[int] = set()
        if not any(v >= JOIN_SHARE for v in removed.values()):
            return back  # (the default contradicted share: nothing to look at)
        for view in views:
            inside = pairs_inside(view, pairs)
            if not any(pid in removed for pid, _, _ in inside):
                continue
            edges = np.array([(a, b) for _, a, b in inside], dtype=np.int64)
            counts = np.array(
                [0 if inliers.get(pid) is None else len(inliers[pid]) for pid, _, _ in inside]
            )
            gone = {k: removed[pid] for k, (pid, _, _) in enumerate(inside) if pid in removed}
            alive = np.ones(len(inside), dtype=bool)
            back.update(inside[k][0] for k in self.kept_joined(view, edges, counts, alive, gone))
        return back

    def kept_joined(self, view: ModelView, edges, counts, alive, removed: dict) -> list[int]:
        """Which of the ``removed`` edges (edge index -> the share of its inliers the model
        explains) stay so that their removal cuts no group of the model's images apart: the
        images that the ``alive`` edges with at least :data:`JOIN_INLIERS` inliers join (as
        many as the mapper needs to register an image through them) stay joined by such
        edges. Where the removals would leave a group with none, the removed edge of which the
        model explains most inliers (share x inliers) stays
        (:func:`~xdg_filter.scorers.consistency.rejoining`)."""
        strong = np.asarray(counts) >= JOIN_INLIERS
        gone = [k for k in removed if strong[k] and alive[k] and removed[k] >= JOIN_SHARE]
        if not gone:
            return []
        kept = strong & alive
        kept[list(removed)] = False
        explained = np.array([removed[k] * counts[k] for k in gone], dtype=np.float64)
        order = np.argsort(-explained, kind="stable")
        return [gone[e] for e in rejoining(view.num_images, edges[kept], edges[gone], order)]

    def pair_usage(self, view: ModelView, edges: np.ndarray, matches: list):
        """Per pair: share of inliers fused into one 3D point, and the 1/(n-1) edge weight."""
        track_length = np.bincount(view.obs_point, minlength=len(view.xyz)).astype(np.float64)
        used = np.zeros(len(edges))
        weight = np.zeros(len(edges))
        for k, ((a, b), m) in enumerate(zip(edges.tolist(), matches, strict=True)):
            if m is None or len(m) == 0:
                continue
            pa = view.keypoint_point[a][np.minimum(m[:, 0], len(view.keypoint_point[a]) - 1)]
            pb = view.keypoint_point[b][np.minimum(m[:, 1], len(view.keypoint_point[b]) - 1)]
            same = (pa >= 0) & (pa == pb)
            used[k] = same.mean()
            weight[k] = (1.0 / np.maximum(track_length[pa[same]] - 1, 1)).sum()
        return used, weight

    def across_scores(self, view: ModelView, edges, split: Split, used) -> tuple:
        """The edges across ``split`` (indices) and the p each gets (step 5's rule)."""
        side = np.zeros(view.num_images, dtype=np.int8)
        side[split.group], side[split.other] = 1, 2
        across = np.flatnonzero(side[edges[:, 0]] * side[edges[:, 1]] == 2)
        if self.pair_rule == "used":
            return across, 1.0 - used[across]
        conflicts = [split.pair_conflicts.get(int(k), 0.0) for k in across.tolist()]
        return across, 1.0 - np.asarray(conflicts, dtype=np.float64)

    def find_splits(
        self, view, edges, weight, rows: np.ndarray, depth: int, used, strength=None
    ) -> list[Split]:
        """The taken splits among image ``rows`` (recursive, see step 4). ``used``: each edge's
        share of fused inliers, for the p of the pairs across a split (``keep_across``);
        ``strength``: each edge's inliers, to rank the breaks of the capture order (None: all
        alike)."""
        if depth >= self.max_depth or len(rows) < 4:
            return []
        local = np.full(view.num_images, -1, dtype=np.int64)
        local[rows] = np.arange(len(rows))
        among = (local[edges[:, 0]] >= 0) & (local[edges[:, 1]] >= 0)
        keep = among & (weight > 0)
        sub_edges, sub_weight = local[edges[keep]], weight[keep]
        sides = candidate_sides(len(rows), sub_edges, sub_weight, self.max_splits, self.pair_cuts)
        sources = ["camera graph"] * len(sides)
        for side in self.sequence_candidates(
            view,
            rows,
            local[edges[among]],
            used[among],
            None if strength is None else strength[among],
        ):
            sides.append(side)
            sources.append("capture order")
        seen: set[bytes] = set()
        judged = []
        for side, source in zip(sides, sources, strict=True):
            if side.sum() < 2 or (~side).sum() < 2:
                continue
            key = (side if side[0] else ~side).tobytes()
            if key in seen:
                continue  # a capture-order stretch that the camera graph found too
            seen.add(key)
            conflict, per_pair, bound, error = self.split_conflict(
                view, edges, rows[side], rows[~side]
            )
            if per_pair:
                judged.append((side, source, conflict, per_pair, bound, error))
        # The search's own level: what its candidates' conflicts are typically, here. A fold's
        # split stands far above it over pairs that agree; a cut through a correct model, or
        # through one layer of a fold, reaches a fold's share over few pairs that disagree, or
        # stands little above the rest (step 3, ``level_z``).
        level = float(np.median([c[2] for c in judged])) if judged else 0.0
        found: list[tuple[Split, np.ndarray]] = []
        for side, source, conflict, per_pair, bound, error in judged:
            standing = None
            if error is not None:
                standing = (conflict - level) / max(error, MIN_ERROR)
            split = Split(
                rows[side],
                rows[~side],
                conflict,
                len(per_pair),
                per_pair,
                source,
                bound,
                depth,
                standing,
            )
            if split.measure < self.min_conflict or split.measure <= self._bar:
                continue  # (the bar: as weak as a split a later mapping refuted, step 6)
            if self.level_z is not None and (standing is None or standing < self.level_z):
                continue  # one pair alone, or not far enough above this search's level
            if self.keep_across:
                # A fold leaves true pairs across its split that the folded model could not
                # explain (they stay, and join the groups again in the next mapping); a cut
                # through a correctly placed model removes every pair across it, because the
                # model used every one of them: the next mapping makes two models of one.
                _, values = self.across_scores(view, edges, split, used)
                if not np.any(values >= KEEP_THRESHOLD):
                    continue
            found.append((split, side))
        if not found:
            return []
        cuts = [conductance(len(rows), sub_edges, sub_weight, side) for _, side in found]
        conflicts = [split.conflict for split, _ in found]
        best = found[weakest_near_best(conflicts, cuts, self.conflict_window)][0]
        return [
            best,
            *self.find_splits(view, edges, weight, best.group, depth + 1, used, strength),
            *self.find_splits(view, edges, weight, best.other, depth + 1, used, strength),
        ]

    def sequence_candidates(self, view, rows, local_edges, used, strength) -> list[np.ndarray]:
        """Step 2's capture-order candidates among ``rows`` (local masks): the stretches of
        the photos' name order between two of its breaks — two photos taken one after the
        other that match but that the model does not use together, as at a fold's seams. None
        where the names are in no order of capture (:meth:`capture_order`)."""
        if self.sequence_breaks == 0 or view.names is None or not self._in_order:
            return []
        order = capture_order([view.names[r] for r in rows.tolist()])
        if strength is None:
            strength = np.ones(len(local_edges))
        breaks = sequence_breaks(order, local_edges, used, strength, self.sequence_breaks)
        if not breaks:
            return []
        return sequence_sides(order, breaks, closes_loop(order, local_edges, used))

    def split_conflict(self, view: ModelView, edges, group, other) -> tuple:
        """Conflict over the candidate pairs across (group, other), each pair's, the lower
        bound of the first (None when ``bound_z`` is None) and its standard error over the
        pairs (None for one pair, or ``split_measure="mean"``).

        A pair's conflict is the mean over its two directions that have at least
        ``min_projected`` visible unique points (:meth:`direction_entries`); in one direction,
        the share of i's visible points unique to i's side that land in a cell where j
        observes points unique to j's side. Vectorised over all pairs of the split.
        """
        side = np.zeros(view.num_images, dtype=np.int8)
        side[group], side[other] = 1, 2
        seen = side[view.obs_image]
        count_a = np.bincount(view.obs_point[seen == 1], minlength=len(view.xyz))
        count_b = np.bincount(view.obs_point[seen == 2], minlength=len(view.xyz))
        unique = np.where(count_b == 0, 1, np.where(count_a == 0, 2, 0))  # 0: shared or unseen
        obs_unique = (unique[view.obs_point] == seen) & (seen > 0)
        # A cell is the other side's own where most of what that image observes there is
        # unique to its side: in a true overlap the cells hold points both sides observe.
        own_cells, num_cells, _ = self._grids(view)
        shared = (unique[view.obs_point] == 0) & (seen > 0)
        occupied = np.bincount(own_cells[obs_unique], minlength=num_cells) > np.bincount(
            own_cells[shared], minlength=num_cells
        )
        across = np.flatnonzero(side[edges[:, 0]] * side[edges[:, 1]] == 2)
        if len(across) == 0:
            return 0.0, {}, None, None
        entries = [self.direction_entries(view, *edges[k]) for k in across.tolist()]
        entries += [self.direction_entries(view, *edges[k][::-1]) for k in across.tolist()]
        lengths = np.array([len(e[0]) for e in entries])
        segment = np.repeat(np.arange(len(entries)), lengths)
        obs = np.concatenate([e[0] for e in entries])
        cells = np.concatenate([e[1] for e in entries])
        mine = obs_unique[obs]
        num_unique = np.bincount(segment, weights=mine, minlength=len(entries))
        landed = np.bincount(segment, weights=mine & occupied[cells], minlength=len(entries))
        judged = num_unique >= self.min_projected
        share = np.where(judged, landed / np.maximum(num_unique, 1), 0.0)
        both = judged.reshape(2, -1)
        judged_pair = both.any(0)  # a pair with at least one judged direction
        total = share.reshape(2, -1).sum(0)
        values = {
            int(k): float(total[n] / both[:, n].sum())
            for n, k in enumerate(across.tolist())
            if judged_pair[n]
        }
        if not values:
            return 0.0, values, None, None
        if self.split_measure == "mean":
            return float(np.mean(list(values.values()))), values, None, None
        # Pooled over the judged directions: a direction weighs by its visible unique points,
        # so the few-point pairs at the seam of a fold (where the two groups barely overlap
        # in the model) cannot pull down the verdict that the well-overlapping pairs give.
        pair_landed = np.where(judged, landed, 0.0).reshape(2, -1).sum(0)[judged_pair]
        pair_unique = np.where(judged, num_unique, 0.0).reshape(2, -1).sum(0)[judged_pair]
        conflict = float(pair_landed.sum() / pair_unique.sum())
        error = self.standard_error(conflict, pair_landed, pair_unique)
        return conflict, values, self.bound_below(conflict, error), error

    def bound_below(self, conflict: float, error: float | None) -> float | None:
        """``conflict`` less ``bound_z`` times its standard ``error`` (None: one pair, bound 0);
        None when ``bound_z`` is None."""
        if self.bound_z is None:
            return None
        if error is None:
            return 0.0
        return max(0.0, conflict - self.bound_z * error)

    @staticmethod
    def standard_error(conflict: float, landed: np.ndarray, unique: np.ndarray) -> float | None:
        """The pooled conflict's standard error over its ``n`` pairs, the pairs as the sampled
        units (the points of one pair are not independent: one pair's view decides them all
        together); None for one pair (no spread to read: its bound is 0, a split that one pair
        alone judges is no verdict).

        The ratio estimator's variance over ``n`` pairs, pair ``k`` with ``landed[k]`` of its
        ``unique[k]`` visible unique points in the other side's own cells: ``n / (n - 1) *
        sum((landed - conflict * unique) ** 2) / sum(unique) ** 2``.
        """
        n = len(landed)
        if n < 2:
            return None
        spread = n / (n - 1) * float(np.sum((landed - conflict * unique) ** 2))
        return float(np.sqrt(spread)) / float(unique.sum())

    def _grids(self, view: ModelView) -> tuple[np.ndarray, int, np.ndarray]:
        """Every observation's cell in its own image (global cell ids), the number of cells
        of all images, and each image's first global cell id."""
        if "grids" not in self._cache:
            sizes = self.cell * view.sizes.max(1)
            widths = (view.sizes[:, 0] // sizes).astype(np.int64) + 1
            counts = ((view.sizes[:, 1] // sizes).astype(np.int64) + 1) * widths
            offsets = np.concatenate([[0], np.cumsum(counts)])
            rows = view.obs_image
            xy = view.obs_xy_in_frame()  # an observation outside the frame: at its edge
            own = (xy[:, 1] // sizes[rows]).astype(np.int64) * widths[rows] + (
                xy[:, 0] // sizes[rows]
            ).astype(np.int64)
            self._cache["grids"] = (own + offsets[rows], int(offsets[-1]), offsets)
        return self._cache["grids"]

    def rays_agree(self, view: ModelView, i: int, j: int, points: np.ndarray) -> np.ndarray:
        """Which of ``points`` j looks at from at most ``max_view_angle`` degrees off i's view
        of them (the angle at the point between its rays to the two camera centres)."""
        if "centers" not in self._cache:
            self._cache["centers"] = view.camera_centers()
        cosine = rays_between(self._cache["centers"], i, j, points)
        return cosine >= np.cos(np.radians(self.max_view_angle))

    def direction_entries(self, view: ModelView, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """i's observations whose points j could see (global observation ids), and the global
        cells of j they fall in.

        *Visible*: projected inside j, into a cell where j observes points, and not behind
        them (depth at most ``occlusion_margin`` times their mean depth): a point on the far
        side of an object is hidden, not missing. Independent of the split: computed once.
        """
        key = (int(i), int(j))
        if key in self._cache:
            return self._cache[key]
        own_cells, _, offsets = self._grids(view)
        theirs = view.observations(j)
        their_cells = own_cells[theirs] - offsets[j]
        num_cells = int(offsets[j + 1] - offsets[j])
        _, their_depth = view.project(j, view.xyz[view.obs_point[theirs]])
        count = np.bincount(their_cells, minlength=num_cells)
        mean_depth = np.bincount(
            their_cells, weights=np.nan_to_num(their_depth), minlength=num_cells
        ) / np.maximum(count, 1)
        points = view.xyz[view.obs_point[view.observations(i)]]
        xy, depth = view.project(j, points)
        inside = np.flatnonzero(np.isfinite(xy[:, 0]))
        size = self.cell * float(view.sizes[j].max())
        cells = cell_index(xy[inside], size, int(view.sizes[j, 0] // size) + 1)
        seen = (count[cells] > 0) & (depth[inside] <= self.occlusion_margin * mean_depth[cells])
        if self.max_view_angle is not None:
            seen &= self.rays_agree(view, i, j, points[inside])
        self._cache[key] = (
            (inside[seen] + view.starts[i]).astype(np.int32),  # int32: 1.3 M pairs x 2 at 10k
            (cells[seen] + offsets[j]).astype(np.int32),
        )
        return self._cache[key]


def rays_between(centers: np.ndarray, i: int, j: int, points: np.ndarray) -> np.ndarray:
    """Cosine of the angle at each of ``points`` between its rays to camera centres i and j."""
    to_i, to_j = centers[i] - points, centers[j] - points
    norms = np.linalg.norm(to_i, axis=1) * np.linalg.norm(to_j, axis=1)
    return np.einsum("nk,nk->n", to_i, to_j) / np.maximum(norms, 1e-12)


def weakest_near_best(conflicts: list[float], cuts: list[float], window: float) -> int:
    """Index of the split to take (step 4): of those whose conflict lies within ``window`` of
    the largest, the one with the weakest cut (lowest conductance); the larger conflict, then
    the first, on a tie."""
    top = max(conflicts)
    near = [k for k, c in enumerate(conflicts) if c >= top - window]
    return min(near, key=lambda k: (cuts[k], -conflicts[k], k))


def split_ids(view: ModelView, group, other) -> tuple[list[int], list[int]]:
    """A split's two sides as image ids, the same in every model."""
    return view.image_ids[group].tolist(), view.image_ids[other].tolist()


def pairs_inside(view: ModelView, pairs) -> list[tuple[int, int, int]]:
    """(pair_id, row1, row2) of the ``pairs`` [(pair_id, image_id1, image_id2)] whose two
    images are both in ``view``."""
    row = {int(i): k for k, i in enumerate(view.image_ids.tolist())}
    return [(pid, row[a], row[b]) for pid, a, b in pairs if a in row and b in row]


def capture_places(view: ModelView) -> tuple[np.ndarray, np.ndarray]:
    """The capture order of ``view``'s images (rows, by name) and each row's place in it."""
    order = capture_order(list(view.names))
    position = np.empty(view.num_images, dtype=np.int64)
    position[order] = np.arange(len(order))
    return order, position


def consecutive_pairs(view: ModelView, edges: np.ndarray, strength, min_inliers: int):
    """((capture order, each row's place in it), indices of the ``edges`` between two photos
    taken one after the other -- next to each other in the capture order of the names, not
    cyclic -- with at least ``min_inliers`` inliers (``strength``: each edge's))."""
    order, position = capture_places(view)
    if len(edges) == 0:
        return (order, position), np.zeros(0, dtype=np.int64)
    step = np.abs(position[edges[:, 0]] - position[edges[:, 1]])
    return (order, position), np.flatnonzero((step == 1) & (np.asarray(strength) >= min_inliers))


def stretch_cut(view: ModelView, stretch: np.ndarray, pairs) -> tuple[list, set, set]:
    """Step 10's attempt for ``stretch`` (rows of ``view``): its image names in capture order,
    the candidate pairs between it and the rest of the model to set aside, and the pairs of
    photos taken one after the other (the capture order as a ring) among them, which stay."""
    n = view.num_images
    _, position = capture_places(view)
    inside = np.zeros(n, dtype=bool)
    inside[stretch] = True
    cut, ends = set(), set()
    for pid, a, b in pairs_inside(view, pairs):
        if inside[a] != inside[b]:
            step = abs(int(position[a]) - int(position[b]))
            (ends if step in (1, n - 1) else cut).add(pid)
    names = [view.names[r] for r in sorted(stretch.tolist(), key=lambda r: position[r])]
    return names, cut, ends


def repairs(
    before: tuple[int, int, int, float],
    after: tuple[int, int, int, float],
    margin: float = 0.0,
    cut_carried: tuple[float, float, int] = (0.0, 0.0, 0),
) -> bool:
    """Whether step 10 can take an attempt: (breaks left, models, images registered, inliers
    of consecutive photos carried) after it against before -- more carried, by more than
    ``margin`` (:meth:`ConflictScorer.repair_margin`), no more breaks, in no more models,
    registering no fewer images (a stretch cut off into a model of its own, or left
    unregistered, is no repair) -- and, of the inliers of the pairs it cut (``cut_carried``:
    what the model before carries of them, what its mapping carries, their inliers in all),
    carrying no more than half of them more than the model before (:data:`CUT_RETURN`).

    The cut pairs are every pair between the stretch and the rest of its model, the
    doppelganger pairs the rounds removed too. A mapping that puts the stretch right leaves
    the doppelganger pairs among them unexplained: where step 10 took one at the default
    inliers (measured on duplicates 8, 20, 53, 80, 91 and 111 and the plain-table box 12)
    it carries less of them, or at most 0.07 of them more (53, a stretch of one photo), and
    none of the 31 scenes where it takes one is refused. One that explains most of them has put the
    stretch where they hold it, on the other copy: at the inliers of photos at 1600 px
    (session 30) such a mapping carried 0.94-0.95 of them more, and more inliers of
    consecutive photos by far more than the margin, through a pair where the photos turn
    from one box to the other that passed for a break, and folded duplicates 200, 202 and
    204 that the rounds had left correct."""
    was, now, total = cut_carried
    return (
        after[3] > before[3] + max(margin, 0.0)
        and after[0] <= before[0]
        and after[1] <= before[1]
        and after[2] >= before[2]
        and now - was <= CUT_RETURN * total
    )


def breaks_left_warning(left: list[dict]) -> str:
    """The summary's warning for step 9's breaks (:meth:`ConflictScorer.breaks_left`)."""
    shown = ", ".join(
        f"{b['image1']} | {b['image2']} ({b['inliers']} inliers, {b['carried']:.2f} carried)"
        for b in left[:3]
    )
    more = (
        f" and {len(left) - 3} more (--json: scorer_details.breaks_left)" if len(left) > 3 else ""
    )
    return (
        f"the conflict scorer's last model still puts apart {len(left)} pair(s) of photos taken "
        f"one after the other that match strongly: {shown}{more}. The model may still be "
        "folded there (on 212 rendered scenes, after mapping again beside each such pair, one "
        "was left by 2 of the 7 that stayed folded or split and by 4 of the 205 repaired): "
        "check those photos in the model before trusting it"
    )


def looked_at(details: dict, num_pairs: int) -> str:
    """One line for the summary: what the scorer looked at, and what it kept unjudged."""
    rounds = details["rounds"]
    cut = sum(len(r["splits"]) for r in rounds)
    by_order = sum(s.get("source") == "capture order" for r in rounds for s in r["splits"])
    by_breaks = sum(s.get("source") == BREAKS for r in rounds for s in r["splits"])
    moved = sum(len(r.get("misplaced_images", [])) for r in rounds)
    back = sum(r.get("restored", 0) for r in rounds)
    inside = sum(r.get("contradicted_inside", 0) for r in rounds)
    rounds10 = (details.get("break_repair") or {}).get("rounds", [])  # step 10's
    return (
        f"{details.get('mappings', len(rounds))} mapping(s) of a private copy "
        f"({details['mapping_seconds']:.0f} s), "
        f"first: {rounds[0]['models']} model(s); judged {details['pairs_judged']} of {num_pairs} "
        f"pairs, kept {details['pairs_not_judged_kept']} it could not judge (an image not "
        f"registered, or the two in different models); {cut} split(s) cut"
        + (f", {by_order} of them along the capture order of the names" if by_order else "")
        + (
            f", {by_breaks} of them a stretch of the capture order between two strong pairs"
            " the model contradicts"
            if by_breaks
            else ""
        )
        + (f" ({inside} pair(s) inside their sides contradicted)" if inside else "")
        + (
            f"; {len(refuted)} split(s) refuted by the mapping after them and undone"
            if (refuted := details.get("refuted_splits"))
            else ""
        )
        + (f", {moved} image(s) explained better elsewhere" if moved else "")
        + (f" ({back} set-aside pair(s) fit there and came back)" if back else "")
        + (
            f", {details['contradicted']} pair(s) the last model contradicts"
            if details.get("contradicted")
            else ""
        )
        + (
            f"; {tried} stretch(es) beside a break mapped again without the pairs that hold "
            "them"
            + (f" in {len(rounds10)} rounds" if len(rounds10) > 1 else "")
            + (
                f", {len(taken)} taken ({' + '.join(taken)} pairs cut)"
                if (taken := repairs_taken(rounds10))
                else ""
            )
            if (tried := sum(len(r["attempts"]) for r in rounds10))
            else ""
        )
        + (
            f"; {kept} contradicted pair(s) kept that alone join a group of images"
            if (kept := sum(r.get("rejoined", 0) for r in rounds) + details.get("rejoined", 0))
            else ""
        )
        + order_skipped(details.get("capture_order"))
    )


def order_skipped(record: dict | None) -> str:
    """The summary's clause when the names are in no order of capture
    (:meth:`ConflictScorer.capture_order`): what was skipped, and why; empty otherwise."""
    if record is None or record["trusted"]:
        return ""
    return (
        f"; the image names are in no order of capture ({record['held']} of {record['pairs']} "
        "photos next to each other by name are a strong pair, about "
        f"{record['pairs'] * record['chance']:.0f} by chance), so the steps that read it "
        "(stretches between capture breaks, the breaks left, mapping them again) were skipped"
    )


def repairs_taken(rounds: list[dict]) -> list[str]:
    """The pairs cut by each attempt step 10's rounds took, in order, as texts."""
    return [str(r["attempts"][r["taken"]]["pairs_cut"]) for r in rounds if r["taken"] is not None]


def reconstruct(
    database: Path, images: Path | None, output: Path, scorer: ConflictScorer, num_images: int = 0
):
    """pycolmap incremental mapping (seed 0) of ``database``: (models, seconds). A progress bar
    over ``num_images`` on a terminal (none in a log or a pipe)."""
    import pycolmap

    from xdg_filter.colmap.mapping import run_mapping

    result = run_mapping(
        database,
        images,
        output,
        images_total=num_images,
        num_threads=scorer.num_threads,
        seed=0,
        progress=True,
    )
    return [pycolmap.Reconstruction(str(m.path)) for m in result.models], result.seconds


def map_copy(database, copy: Path, images, output: Path, scorer, num_images: int):
    """:func:`reconstruct` of the private ``copy`` of ``database``; a mapper failure names the
    user's database and says that nothing was edited."""
    try:
        return reconstruct(copy, images, output, scorer, num_images)
    except MappingError as err:
        raise MappingError(
            f"{database}: the conflict scorer's mapping of a private copy failed "
            f"(nothing was edited): {err}"
        ) from err


def set_aside(database: Path, pair_ids: list[int]) -> None:
    """Tombstone ``pair_ids`` in our private copy, so the next mapping ignores them (the
    filter's own edit; the user's database is edited only by the pipeline)."""
    from xdg_filter.colmap.edit import neutralise_pairs

    neutralise_pairs(Path(database), pair_ids)


def first_reconstruction(database: Path, images: Path | None, num_threads: int = 1):
    """One pycolmap incremental mapping of a copy of ``database``: (models, seconds).

    The copy is made with SQLite's backup API and our connection is closed before pycolmap
    opens the copy (notes §1.6); the user's file is only read.
    """
    from xdg_filter.colmap.mapping import copy_database

    with tempfile.TemporaryDirectory(prefix="xdg-conflict-") as scratch:
        copy = Path(scratch) / "database.db"
        copy_database(Path(database), copy)
        return reconstruct(
            copy, images, Path(scratch) / "sparse", ConflictScorer(num_threads=num_threads)
        )


__all__ = [
    "ConflictScorer",
    "ModelView",
    "first_reconstruction",
    "maximum_spanning_tree",
    "spectral_order",
    "tree_side",
]
