"""Tabletop development scenes with known doppelgangers: objects rather than a street.

Three kinds, each a :class:`~xdg_filter.demo.scene.Scene` for the same ray caster, so
:func:`~xdg_filter.demo.build.build_demo` renders, matches and labels them as it does the
street:

- ``turntable``: one box whose front and back carry one texture (the back lit 10 % darker)
  and whose two sides carry another, so it looks the same after half a turn; it stands on a
  large textured table and the cameras circle it. Copy A is the front and right face, copy B
  the back and left face; the twin transform is the half turn about the box's vertical axis.
  The table is unique, so the true structure can be recovered.
- ``duplicates``: two identical boxes (four different faces each, the same four on both) on a
  shared textured table; the cameras go round both on an ellipse, each turning towards the
  nearer box. Copy B = copy A moved along x.
- ``symmetric``: the turntable box with one small unique patch (the only thing that breaks the
  symmetry) on a plain, untextured table: near-symmetric, no context. This is the hard case.

Sizes are in world units as in the street (boxes of about 2 units, cameras 4-6 units away),
so the labelling tolerance of :mod:`xdg_filter.demo.build` (0.15 units) means the same here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from xdg_filter.demo.scene import (
    CONTEXT,
    Camera,
    Quad,
    Scene,
    _look_at,
    noise_texture,
)

OBJECT_KINDS = ("turntable", "duplicates", "symmetric")


@dataclass(frozen=True)
class ObjectSceneOptions:
    """One tabletop scene; every field is deterministic given ``seed``."""

    kind: str = "turntable"
    seed: int = 0
    width: int = 400
    height: int = 300
    focal_length: float = 420.0
    num_images: int | None = None  # None: 32, or 40 for the duplicates (round two boxes)
    supersampling: int = 2
    box_size: tuple[float, float, float] = (2.0, 1.4, 1.6)  # x, y, z extent
    ring_radius: float = 4.6  # turntable / symmetric: camera distance from the box axis
    camera_height: float = 2.4
    duplicate_offset: float = 5.0  # duplicates: distance between the two boxes along x
    # The table's texture contrast; 0 is a plain table. None: 0 for the symmetric kind (no
    # context at all), 1 for the others, resolved when the options are made (so
    # dataclasses.replace of the kind keeps the old kind's value). Until session 14 the
    # symmetric kind's default was 1 by mistake: its box stood on the textured table like the
    # turntable's. A plain table draws nothing from the seed's generator, so the cameras'
    # jitter differs from the textured table's at the same seed.
    table_contrast: float | None = None
    # symmetric: unique patches on the box. The first is the front face's (always the same);
    # each further one lands on a face and a place drawn from the seed, so a near-symmetric
    # object can differ from its half turn in many small places, as a real one does.
    unique_patches: int = 1
    # Octaves of texture finer than the default's finest (1/16 unit), each half the last
    # one's size, with the textures' resolution doubled for each (the patches' stay as
    # they are; the finer octaves come from a generator of their own, so the cameras and
    # the coarser texture are the seed's as without them), and SIFT's most features per
    # image: rendered larger (``width``, ``height`` and ``focal_length`` scaled), a scene
    # then gives many more features and inliers, as photos at 1600 px do (a real pair has
    # up to thousands of inliers; the default scenes' a few hundred).
    fine_detail: int = 0
    max_features: int = 4096

    def __post_init__(self):
        if self.kind not in OBJECT_KINDS:
            raise ValueError(f"kind must be one of {OBJECT_KINDS}, got {self.kind!r}")
        if self.unique_patches < 1:
            raise ValueError(f"unique_patches must be >= 1, got {self.unique_patches}")
        if self.unique_patches > 1 and self.kind != "symmetric":
            raise ValueError("unique_patches: only the symmetric kind carries patches")
        if not 0 <= self.fine_detail <= 3:
            raise ValueError(f"fine_detail must be from 0 to 3, got {self.fine_detail}")
        if self.max_features < 1:
            raise ValueError(f"max_features must be >= 1, got {self.max_features}")
        if self.table_contrast is None:
            contrast = 0.0 if self.kind == "symmetric" else 1.0
            object.__setattr__(self, "table_contrast", contrast)


def _faces(center, size, textures, copies, shades=(1.0, 0.8, 0.9, 0.85, 1.1)):
    """Front (-y), right (+x), back (+y), left (-x) and top of a box standing on z = 0.

    ``textures``/``copies``: one entry per face, in that order.
    """
    sx, sy, sz = size
    x0, y0 = center[0] - sx / 2, center[1] - sy / 2
    ex, ey, ez = np.array([sx, 0, 0.0]), np.array([0, sy, 0.0]), np.array([0, 0, sz])
    c = np.array([x0, y0, 0.0])
    faces = [  # edges ordered so the normal points outwards; u runs left to right seen from out
        (c, ex, ez),  # front
        (c + ex, ey, ez),  # right
        (c + ex + ey, -ex, ez),  # back
        (c + ey, -ey, ez),  # left
        (c + ez, ex, ey),  # top
    ]
    return [
        Quad(np.asarray(o, float), u, v, t, shade, copy)
        for (o, u, v), t, copy, shade in zip(faces, textures, copies, shades, strict=True)
    ]


def _more_patches(opt: ObjectSceneOptions, textures: list, faces: list[Quad]) -> list[Quad]:
    """The symmetric kind's unique patches after the first: each on one of the four side
    ``faces`` (a place and size drawn from a generator of its own, so the scene's other draws
    stay as with one patch), proud of it, with a texture of its own and the face's copy."""
    rng = np.random.default_rng([opt.seed, 1])
    patches = []
    for number in range(opt.unique_patches - 1):
        face = faces[int(rng.integers(4))]
        fw, fh = rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3)  # of the face's edges
        a, b = rng.uniform(0.05, 0.95 - fw), rng.uniform(0.05, 0.95 - fh)
        u, v = fw * face.edge_u, fh * face.edge_v
        # Each patch proud of the face by its own height (the first one's 1 mm, then 2, 3...
        # mm): two that overlap never tie in depth (a tie flickered from view to view).
        lift = (number + 2) * 1e-3 * face.normal
        origin = face.origin + a * face.edge_u + b * face.edge_v + lift
        extent = (float(np.linalg.norm(u)), float(np.linalg.norm(v)))
        textures.append(noise_texture(rng, extent, 200, 1.0))
        patches.append(Quad(origin, u, v, len(textures) - 1, face.shade, face.copy))
    return patches


def _half_turn(center_xy) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the half turn about the vertical axis through ``center_xy``."""
    R = np.diag([-1.0, -1.0, 1.0])
    o = np.array([center_xy[0], center_xy[1], 0.0])
    return R, o - R @ o


def make_object_scene(options: ObjectSceneOptions | None = None) -> Scene:
    opt = options or ObjectSceneOptions()
    rng = np.random.default_rng(opt.seed)
    sx, sy, sz = opt.box_size
    textures: list[np.ndarray] = []

    fine = np.random.default_rng([opt.seed, 2])  # the finer octaves': the rest stays the same

    def texture(extent, px_per_unit=200, contrast=1.0) -> int:
        resolution = px_per_unit * 2**opt.fine_detail
        textures.append(noise_texture(rng, extent, resolution, contrast, opt.fine_detail, fine))
        return len(textures) - 1

    def plain(value=0.55) -> int:
        textures.append(np.full((8, 8), value, dtype=np.float32))
        return len(textures) - 1

    if opt.kind in ("turntable", "symmetric"):
        front, side = texture((sx, sz)), texture((sy, sz))
        top = plain(0.6)  # a plain lid keeps the half-turn symmetry exact
        quads = _faces((0.0, 0.0), opt.box_size, [front, side, front, side, top], [0, 0, 1, 1, -1])
        if opt.kind == "symmetric":
            # The one asymmetric detail: a small patch of its own on the front face, 1 mm proud.
            w, h = 0.35 * sx, 0.3 * sz
            origin = np.array([-sx / 2 + 0.15 * sx, -sy / 2 - 1e-3, 0.15 * sz])
            patch = texture((w, h))
            quads.append(Quad(origin, np.array([w, 0, 0.0]), np.array([0, 0, h]), patch, 1.0, 0))
            quads += _more_patches(opt, textures, quads[:4])
        twin = _half_turn((0.0, 0.0))
    else:
        faces = [texture((sx, sz)), texture((sy, sz)), texture((sx, sz)), texture((sy, sz))]
        faces.append(texture((sx, sy)))
        half = opt.duplicate_offset / 2
        quads = _faces((-half, 0.0), opt.box_size, faces, [0] * 5)
        quads += _faces((half, 0.0), opt.box_size, faces, [1] * 5)
        twin = (np.eye(3), np.array([opt.duplicate_offset, 0.0, 0.0]))

    span = 9.0
    table = (
        plain(0.5)
        if opt.table_contrast == 0
        else texture((2 * span, 2 * span), 60, opt.table_contrast)
    )
    quads.append(
        Quad(
            np.array([-span, -span, 0.0]),
            np.array([2 * span, 0, 0.0]),
            np.array([0, 2 * span, 0.0]),
            table,
            1.0,
            CONTEXT,
        )
    )
    scene = Scene(opt, quads, textures, twin=twin)  # type: ignore[arg-type]
    K = np.array(
        [
            [opt.focal_length, 0, opt.width / 2],
            [0, opt.focal_length, opt.height / 2],
            [0, 0, 1.0],
        ]
    )
    # Evenly round, with a little jitter in angle and height so no two views coincide.
    num_images = opt.num_images or (40 if opt.kind == "duplicates" else 32)
    angles = np.linspace(0, 2 * np.pi, num_images, endpoint=False)
    angles += rng.uniform(-0.25, 0.25, num_images) * (2 * np.pi / num_images)
    heights = opt.camera_height + 0.25 * rng.uniform(-1, 1, num_images)
    for i, (angle, z) in enumerate(zip(angles, heights, strict=True)):
        if opt.kind == "duplicates":
            # An oval round both boxes, low at its ends (so the near box hides the far one)
            # and higher on its long sides, each camera turned towards the nearer box; the
            # long sides are far enough from the boxes that a view holds one box and the table.
            half = opt.duplicate_offset / 2
            x = (half + 0.8 * opt.ring_radius) * np.cos(angle)
            y = 0.9 * opt.ring_radius * np.sin(angle)
            z = z - 1.2 * (1 - abs(np.sin(angle)))
            target = np.array([half * np.tanh(3 * x / half), 0.0, 0.5 * sz])
        else:
            x, y = opt.ring_radius * np.cos(angle), opt.ring_radius * np.sin(angle)
            target = np.array([0.0, 0.0, 0.45 * sz])
        center = np.array([x, y, z])
        R = _look_at(center, target)
        scene.cameras.append(
            Camera(f"{opt.kind}_{i:02d}.png", K, R, -R @ center, opt.width, opt.height)
        )
    return scene
