"""Build the demo scene into a COLMAP database whose doppelganger pairs are known.

``build_demo(folder)`` renders the images of :mod:`xdg_filter.demo.scene`, runs pycolmap's SIFT
extraction and exhaustive matching on the CPU, and labels every verified pair from the
rendering geometry: an inlier match is *true* when both keypoints image the same world point
(the ray caster knows it), and a pair is a doppelganger pair when most of its inliers are not
true. The two copies are ``copy_offset`` apart, so a doppelganger match misses by metres and
the ratio is bimodal: on seeds 0-4, all but 1-3 of 240 verified pairs were below 0.2 or above
0.8, and every doppelganger pair joined an image of copy A with one of copy B.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from xdg_filter.colmap.sqlite_files import not_utf8_problem
from xdg_filter.demo.objects import ObjectSceneOptions, make_object_scene
from xdg_filter.demo.scene import COPY_NAMES, Scene, SceneOptions, make_scene
from xdg_filter.errors import OutputError, UsageError
from xdg_filter.image_files import write_image

# A keypoint pair is one 3D point when the ray-cast points are closer than this (world
# units). Keypoint noise is ~0.01 units here; a doppelganger match is copy_offset (6) off.
SAME_POINT_TOLERANCE = 0.15
# A pair is a doppelganger pair when fewer than this fraction of its inliers are true.
# Measured fractions are close to 0 or close to 1 (see ``PairTruth.true_inlier_ratio``).
MIN_TRUE_INLIER_RATIO = 0.5
# An image "sees" a copy when the copy covers at least this fraction of it.
MIN_COPY_COVERAGE = 0.05


@dataclass(frozen=True)
class ImageTruth:
    """Ground truth of one image, from the renderer."""

    name: str
    image_id: int
    cam_from_world: pycolmap.Rigid3d
    center: np.ndarray  # world coordinates of the projection centre
    copy_coverage: tuple[float, float]  # fraction of the image on copy A, on copy B

    @property
    def copy(self) -> str | None:
        """'A' or 'B' for the copy that covers more of the image, None if neither is seen."""
        best = int(np.argmax(self.copy_coverage))
        return COPY_NAMES[best] if self.copy_coverage[best] >= MIN_COPY_COVERAGE else None


@dataclass(frozen=True)
class PairTruth:
    """Ground truth of one verified pair."""

    pair_id: int
    name1: str
    name2: str
    num_inliers: int
    true_inlier_ratio: float  # inliers whose two keypoints image one world point

    @property
    def is_doppelganger(self) -> bool:
        return self.true_inlier_ratio < MIN_TRUE_INLIER_RATIO


@dataclass
class DemoScene:
    """What :func:`build_demo` made: paths, ground truth and the known answer."""

    database_path: Path
    image_path: Path
    images: dict[str, ImageTruth]  # by image name
    pairs: list[PairTruth]  # every verified pair (num_inliers > 0), by pair_id
    copy_translation: np.ndarray  # copy B = copy_rotation @ copy A + this (world units)
    options: SceneOptions | ObjectSceneOptions
    timings: dict[str, float] = field(default_factory=dict)  # seconds per stage
    copy_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def twin_place(self, points: np.ndarray, copy: str) -> np.ndarray:
        """Where points (N, 3) of ``copy`` ('A' or 'B') sit on the other copy."""
        R, t = self.copy_rotation, self.copy_translation
        return points @ R.T + t if copy == "A" else (points - t) @ R

    @property
    def doppelganger_pairs(self) -> list[PairTruth]:
        return [p for p in self.pairs if p.is_doppelganger]

    @property
    def doppelganger_pair_ids(self) -> list[int]:
        return [p.pair_id for p in self.doppelganger_pairs]

    @property
    def doppelganger_image_pairs(self) -> list[tuple[str, str]]:
        return [(p.name1, p.name2) for p in self.doppelganger_pairs]


@contextmanager
def quiet_colmap(level: int = 2):
    """Silence glog below ``level`` (2: errors only) and restore the old level afterwards."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def render_images(scene: Scene, image_path: Path) -> None:
    image_path.mkdir(parents=True, exist_ok=True)
    for camera in scene.cameras:
        if not write_image(image_path / camera.name, scene.render(camera)):
            raise OSError(f"could not write {image_path / camera.name}")


def extract_and_match(scene: Scene, database_path: Path, image_path: Path, timings: dict) -> None:
    """SIFT + exhaustive matching + verification on the CPU.

    The camera gets the true PINHOLE intrinsics, so mapping does not have to self-calibrate
    and a fold can only come from the doppelganger pairs.
    """
    K = scene.cameras[0].K
    reader = pycolmap.ImageReaderOptions(
        camera_model="PINHOLE", camera_params=f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    )
    extraction = pycolmap.FeatureExtractionOptions()
    # One thread: with two, image_ids follow the order in which the threads finish (measured:
    # street_05 and street_06 swapped places between runs), and so would every pair_id.
    # SIFT on the CPU uses one thread per image, so this costs ~2.5 s on 24 images.
    extraction.num_threads = 1
    extraction.max_image_size = max(scene.options.width, scene.options.height)
    extraction.sift.max_num_features = getattr(scene.options, "max_features", 4096)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0  # -1 (the default) seeds from the clock
    pycolmap.set_random_seed(0)

    start = time.perf_counter()
    pycolmap.extract_features(
        database_path,
        image_path,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    timings["extract"] = time.perf_counter() - start
    start = time.perf_counter()
    pycolmap.match_exhaustive(
        database_path,
        matching_options=pycolmap.FeatureMatchingOptions(num_threads=2),
        pairing_options=pycolmap.ExhaustivePairingOptions(),
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )
    timings["match"] = time.perf_counter() - start


def label_pairs(scene: Scene, database_path: Path) -> tuple[dict[str, ImageTruth], list[PairTruth]]:
    """Ground truth of every image and every verified pair of the database."""
    cameras = {camera.name: camera for camera in scene.cameras}
    with pycolmap.Database.open(database_path) as db:
        by_id = {image.image_id: image.name for image in db.read_all_images()}
        keypoints = {image_id: db.read_keypoints(image_id)[:, :2] for image_id in by_id}
        pair_ids, geometries = db.read_two_view_geometries()
    images = {}
    for image_id, name in by_id.items():
        camera = cameras[name]
        images[name] = ImageTruth(
            name=name,
            image_id=image_id,
            cam_from_world=pycolmap.Rigid3d(pycolmap.Rotation3d(camera.R), camera.t),
            center=camera.center,
            copy_coverage=tuple(float(f) for f in scene.copy_fractions(camera)),
        )
    pairs = []
    for pair_id, geometry in sorted(
        zip(pair_ids, geometries, strict=True), key=lambda item: item[0]
    ):
        inliers = geometry.inlier_matches
        if len(inliers) == 0:
            continue
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
        same = scene.same_surface_point(
            cameras[by_id[id1]],
            keypoints[id1][inliers[:, 0]].astype(np.float64),
            cameras[by_id[id2]],
            keypoints[id2][inliers[:, 1]].astype(np.float64),
            SAME_POINT_TOLERANCE,
        )
        pairs.append(PairTruth(pair_id, by_id[id1], by_id[id2], len(inliers), float(same.mean())))
    return images, pairs


def build_demo(
    folder: str | Path, options: SceneOptions | ObjectSceneOptions | None = None
) -> DemoScene:
    """Render, extract, match and label the demo scene in ``folder`` (created; must be empty).

    ``options``: the street (:class:`SceneOptions`, the default) or a tabletop scene
    (:class:`~xdg_filter.demo.objects.ObjectSceneOptions`).

    ``folder/images`` holds the PNGs and ``folder/database.db`` the COLMAP database.
    """
    folder = Path(folder)
    database_path, image_path = folder / "database.db", folder / "images"
    problem = folder_problem(folder)
    if problem:
        raise UsageError(problem)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(f"{folder}: cannot create the demo folder ({err.strerror})") from None
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if isinstance(options, ObjectSceneOptions):
        scene = make_object_scene(options)
    else:
        scene = make_scene(options)
    render_images(scene, image_path)
    timings["render"] = time.perf_counter() - start
    with quiet_colmap():
        extract_and_match(scene, database_path, image_path, timings)
    start = time.perf_counter()
    images, pairs = label_pairs(scene, database_path)
    timings["label"] = time.perf_counter() - start
    rotation, translation = scene.copy_transform
    return DemoScene(
        database_path, image_path, images, pairs, translation, scene.options, timings, rotation
    )


def folder_problem(folder: Path) -> str | None:
    """Why the demo cannot be built in ``folder``, or None: it must be new or an empty folder.

    The demo writes ``images/``, ``database.db``, ``sparse/`` and ``report/`` there; a folder
    holding anything else may be precious (a user's photos, a previous demo), and a second
    demo into the first one's folder raised FileExistsError with a traceback.
    """
    if problem := not_utf8_problem(folder):
        return problem  # the demo's database is made there
    if not folder.exists() and not folder.is_symlink():
        return None
    if not folder.is_dir():
        return f"{folder} exists and is not a folder: the demo builds into a new or empty folder"
    try:
        entries = sorted(entry.name for entry in folder.iterdir())
    except OSError as err:
        return f"{folder}: cannot list the folder ({err.strerror})"
    if entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        return (
            f"{folder} is not empty ({shown}): the demo builds into a new or empty folder "
            "(it writes images/, database.db, sparse/ and report/ there); remove it or choose "
            "another"
        )
    return None


def neutralise_pairs(database_path: str | Path, pair_ids: list[int]) -> None:
    """Tombstone each pair, as a doppelganger filter does to the pairs it rejects (the
    filter's own edit, :func:`xdg_filter.colmap.edit.neutralise_pairs`)."""
    from xdg_filter.colmap.edit import neutralise_pairs as tombstone

    tombstone(Path(database_path), pair_ids)


def run_mapping(
    database_path: str | Path, image_path: str | Path, output_path: str | Path
) -> dict[int, pycolmap.Reconstruction]:
    """Plain incremental mapping (the filter's own, :func:`xdg_filter.colmap.mapping.run_mapping`)
    with the demo's fixed seed on one thread (the same model on every run: pycolmap's
    multi-threaded mapper is not bit-reproducible), models of three images kept; ``image_path``
    is not read."""
    from xdg_filter.colmap.mapping import run_mapping as map_database

    result = map_database(
        Path(database_path),
        None,
        Path(output_path),
        images_total=0,
        num_threads=1,  # one thread: the same model on every run
        seed=0,
        min_model_size=3,
        progress=False,
    )
    return {k: pycolmap.Reconstruction(str(m.path)) for k, m in enumerate(result.models)}


def write_known_scores(demo: DemoScene, path: str | Path) -> None:
    """The known answer as a scores file: ``image1<TAB>image2<TAB>p_match`` per verified pair."""
    lines = ["image1\timage2\tp_match"]
    lines += [f"{p.name1}\t{p.name2}\t{0.0 if p.is_doppelganger else 1.0}" for p in demo.pairs]
    Path(path).write_text("\n".join(lines) + "\n")
