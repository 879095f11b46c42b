"""A tiny labelled pair set rendered with the demo scene: true pairs and doppelganger pairs.

Cameras 4-6 look at copy A, cameras 16-18 at copy B from the same places relative to their
building (12 steps along the walk is the 6-unit copy offset), so (4, 16) is a doppelganger pair
whose images look alike, and (4, 5) a true pair. Labels follow from which copy a camera sees
(``Scene.copy_fractions``), the demo's own ground truth.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from xdg_filter.demo.scene import SceneOptions, make_scene
from xdg_filter.train import Recipe

CAMERAS = (4, 5, 6, 16, 17, 18)
# Small config at 56 px (4 x 4 patches; batches 56x56, 42x56, 28x56 and transposes): the recipe's
# multi-resolution batches in miniature, fast on CPU.
TINY = dict(resolution=56, batch_size=1, epochs=2, seed=7)


@dataclass(frozen=True)
class DemoPairs:
    root: Path  # the images
    pairs_txt: Path  # every pair as "image1 image2 label"
    rows: list[tuple[str, str, int]]


def render_demo_pairs(folder: Path) -> DemoPairs:
    scene = make_scene(SceneOptions(width=112, height=84, focal_length=140, supersampling=1))
    root = folder / "images"
    root.mkdir(parents=True)
    copy_seen = {}
    for index in CAMERAS:
        camera = scene.cameras[index]
        cv2.imwrite(str(root / camera.name), scene.render(camera))
        copy_seen[camera.name] = int(np.argmax(scene.copy_fractions(camera)))
    rows = [
        (a, b, int(copy_seen[a] == copy_seen[b]))
        for a, b in itertools.combinations(sorted(copy_seen), 2)
    ]
    pairs_txt = folder / "pairs.txt"
    pairs_txt.write_text("".join(f"{a} {b} {label}\n" for a, b, label in rows))
    return DemoPairs(root, pairs_txt, rows)


def tiny_recipe(**overrides) -> Recipe:
    return Recipe(**{**TINY, **overrides})
