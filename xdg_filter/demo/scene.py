"""A small ray-cast street with two identical buildings: a scene with a known doppelganger.

Copy A and copy B are the same textured box (same textures, same shading) standing
``copy_offset`` apart with their backs against a long wall. The ground and the wall carry
their own, unique textures. The cameras walk along the street and turn towards the nearer
building, so an image of copy A and an image of copy B taken from the same place relative to
their building see near-identical facades: SIFT matches them and COLMAP verifies the pair
(hundreds of inliers), although the two views share no 3D point. Because the buildings stand
against the wall, a camera sees only the stretch of wall and ground around the building it
looks at, so the two copies share no context; neighbouring images along the walk overlap on
that unique context (and the images halfway between the buildings see the wall between
them), which is what lets the true structure be recovered once the doppelganger pairs are
gone.

Everything here is numpy: a ray caster over textured rectangles, textures sampled with
``cv2.remap``. Ground truth comes from the same ray caster (:meth:`Scene.cast`): the world
point and surface behind any pixel, hence which copy an image sees and whether two keypoints
are one 3D point.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

# Surfaces that belong to neither copy.
CONTEXT = -1
COPY_NAMES = ("A", "B")


@dataclass(frozen=True)
class SceneOptions:
    """What the demo scene looks like; every field is deterministic given ``seed``."""

    seed: int = 0
    width: int = 480
    height: int = 360
    focal_length: float = 600.0
    num_images: int = 24
    copy_offset: float = 6.0  # distance between the two buildings along x
    building_size: tuple[float, float, float] = (2.0, 2.0, 2.4)  # x, y, z extent
    street_y: float = -5.0  # where the cameras walk
    walk_half_length: float = 6.0  # cameras walk x in [-L, L]
    turn_towards_building: float = 1.5  # how far the cameras turn towards the building
    supersampling: int = 2  # rays per pixel along each axis, against aliasing
    # Contrast of the unique context (ground, wall) relative to the facades. At 0.55 the
    # context gave too few matches to link the walk once the doppelganger pairs were gone.
    context_contrast: float = 1.0


@dataclass(frozen=True)
class Quad:
    """A textured rectangle ``origin + a * edge_u + b * edge_v`` for ``a, b`` in [0, 1]."""

    origin: np.ndarray
    edge_u: np.ndarray
    edge_v: np.ndarray
    texture: int  # index into Scene.textures
    shade: float
    copy: int  # 0 for copy A, 1 for copy B, CONTEXT otherwise

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.edge_u, self.edge_v)
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera in COLMAP's convention: ``x_cam = R @ x_world + t``, +z forward."""

    name: str
    K: np.ndarray  # 3x3, principal point at (width/2, height/2), pixel centres at +0.5
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray  # cam_from_world translation
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass
class Scene:
    options: SceneOptions
    quads: list[Quad]
    textures: list[np.ndarray]  # float32 in [0, 1]
    cameras: list[Camera] = field(default_factory=list)
    # (R, t) with copy B = R @ copy A + t; None: the street's shift by ``copy_offset`` along x.
    twin: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def copy_translation(self) -> np.ndarray:
        """The ``t`` of :attr:`copy_transform` (the street: copy B = copy A moved by it)."""
        return self.copy_transform[1]

    @property
    def copy_transform(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) with copy B = R @ copy A + t (world units)."""
        if self.twin is not None:
            return self.twin
        return np.eye(3), np.array([self.options.copy_offset, 0.0, 0.0])

    def cast(self, camera: Camera, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World point and quad index seen through image points ``xy`` (N, 2).

        Quad index -1 is the empty sky (world point NaN).
        """
        points, hit_quad, _ = self._intersect(camera, xy)
        return points, hit_quad

    def _intersect(self, camera: Camera, xy: np.ndarray):
        """Nearest quad along each pixel's ray: world point, quad index, quad coordinates."""
        pixels = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        rays = (pixels @ np.linalg.inv(camera.K).T) @ camera.R  # rows: R^T @ K^-1 @ p
        # Every ray against every quad at once, as (num_rays, num_quads) float32 arrays: 2-4x
        # faster than a loop over quads, and float32 is exact enough here (~1e-6 units).
        offset = camera.center - self._stack("origin")
        normals, edges_u, edges_v = (
            self._stack("normal"),
            self._stack("edge_u"),
            self._stack("edge_v"),
        )
        rays32 = rays.astype(np.float32)

        def row(values):
            return values.astype(np.float32)[None]

        with np.errstate(divide="ignore", invalid="ignore"):
            depth = row(-(offset * normals).sum(1)) / (rays32 @ row(normals.T)[0])
        depth[~(depth > 1e-6)] = np.inf  # behind the camera, parallel, or NaN
        a, b = (
            (row((offset * e).sum(1)) + depth * (rays32 @ row(e.T)[0])) / row((e * e).sum(1))
            for e in (edges_u, edges_v)
        )
        depth[(a < 0) | (a > 1) | (b < 0) | (b > 1)] = np.inf
        hit_quad = np.argmin(depth, axis=1)
        rays_index = np.arange(len(rays))
        hit_depth = depth[rays_index, hit_quad].astype(np.float64)
        hit_ab = np.stack([a[rays_index, hit_quad], b[rays_index, hit_quad]], axis=1)
        hit = np.isfinite(hit_depth)
        hit_quad[~hit] = -1
        points = camera.center + np.where(hit, hit_depth, np.nan)[:, None] * rays
        return points, hit_quad, hit_ab

    def _stack(self, attribute: str) -> np.ndarray:
        return np.stack([getattr(quad, attribute) for quad in self.quads])

    def render(self, camera: Camera) -> np.ndarray:
        """Grayscale uint8 image (height, width), supersampled then area-averaged."""
        s = self.options.supersampling
        w, h = camera.width * s, camera.height * s
        u, v = np.meshgrid((np.arange(w) + 0.5) / s, (np.arange(h) + 0.5) / s)
        xy = np.stack([u.ravel(), v.ravel()], axis=1)
        _, hit_quad, hit_ab = self._intersect(camera, xy)
        gray = np.full(len(xy), 0.72, dtype=np.float32)  # an overcast, featureless sky
        for index, quad in enumerate(self.quads):
            mask = hit_quad == index
            if not mask.any():
                continue
            texture = self.textures[quad.texture]
            th, tw = texture.shape
            map_x = _as_remap_rows(hit_ab[mask, 0] * (tw - 1))
            map_y = _as_remap_rows((1.0 - hit_ab[mask, 1]) * (th - 1))
            sampled = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, cv2.BORDER_REFLECT)
            gray[mask] = sampled.ravel()[: mask.sum()] * quad.shade
        image = gray.reshape(h, w)
        if s > 1:
            image = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
        return np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)

    def copy_fractions(self, camera: Camera, step: int = 4) -> np.ndarray:
        """Fraction of (sub-sampled) pixels on copy A and on copy B: shape (2,)."""
        u, v = np.meshgrid(
            np.arange(0, camera.width, step) + 0.5, np.arange(0, camera.height, step) + 0.5
        )
        _, hit_quad = self.cast(camera, np.stack([u.ravel(), v.ravel()], axis=1))
        copies = np.array([q.copy for q in self.quads] + [CONTEXT])[hit_quad]
        return np.array([(copies == 0).mean(), (copies == 1).mean()])

    def same_surface_point(
        self, camera1: Camera, xy1: np.ndarray, camera2: Camera, xy2: np.ndarray, tol: float
    ) -> np.ndarray:
        """Whether each correspondence ``xy1[i] <-> xy2[i]`` images one and the same 3D point."""
        points1, _ = self.cast(camera1, xy1)
        points2, _ = self.cast(camera2, xy2)
        with np.errstate(invalid="ignore"):
            return np.linalg.norm(points1 - points2, axis=1) < tol


def _as_remap_rows(values: np.ndarray, row_length: int = 1024) -> np.ndarray:
    """A flat coordinate list as a float32 map that cv2.remap accepts (sides < 32767)."""
    padded = np.zeros(-(-len(values) // row_length) * row_length, dtype=np.float32)
    padded[: len(values)] = values
    return padded.reshape(-1, row_length)


def noise_texture(
    rng: np.random.Generator,
    extent: tuple[float, float],
    px_per_unit: float,
    contrast: float,
    fine: int = 0,
    fine_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Multi-scale value noise in [0, 1] over a surface of ``extent`` (u, v) world units.

    Octaves are set in world units (blobs from 1/16 to 2 units across), so a wall and a facade
    seen from the same distance give SIFT blobs of the same sizes. ``fine`` more octaves, each
    half the last one's size, are drawn from ``fine_rng`` (``rng`` when None) after those;
    ``px_per_unit`` must then resolve them.
    """
    width, height = (max(8, int(e * px_per_unit)) for e in extent)
    texture = np.zeros((height, width), dtype=np.float32)
    blobs = [(blob, rng) for blob in (2.0, 1.0, 0.5, 0.25, 0.125, 0.0625)]
    blobs += [(0.0625 / 2**k, fine_rng or rng) for k in range(1, fine + 1)]
    for blob, draw in blobs:
        cells = [max(2, int(round(e / blob)) + 1) for e in extent]
        grid = draw.standard_normal((cells[1], cells[0])).astype(np.float32)
        texture += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC)
    texture = (texture - texture.mean()) / (texture.std() + 1e-6)
    return np.clip(0.5 + 0.2 * contrast * texture, 0.0, 1.0)


def _box_quads(center, size, first_texture: int, copy: int) -> list[Quad]:
    """Front, sides and roof of a box standing on the ground, its back against the wall."""
    sx, sy, sz = size
    x0, y0 = center[0] - sx / 2, center[1] - sy / 2
    ex, ey, ez = np.array([sx, 0, 0.0]), np.array([0, sy, 0.0]), np.array([0, 0, sz])
    corner = np.array([x0, y0, 0.0])
    faces = [  # (origin, edge_u, edge_v, shade); edges ordered so the normal points outwards
        (corner, ex, ez, 1.0),  # front, facing the street (-y)
        (corner + ex, ey, ez, 0.8),  # right (+x)
        (corner + ey, -ey, ez, 0.85),  # left (-x)
        (corner + ez, ex, ey, 1.1),  # roof
    ]
    return [
        Quad(np.asarray(o, float), u, v, first_texture + i, shade, copy)
        for i, (o, u, v, shade) in enumerate(faces)
    ]


def _look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world rotation with +z towards ``target`` and +y (image down) towards -z world."""
    forward = (target - center) / np.linalg.norm(target - center)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def make_scene(options: SceneOptions | None = None) -> Scene:
    """Build the geometry, textures and camera walk of the demo scene."""
    opt = options or SceneOptions()
    rng = np.random.default_rng(opt.seed)
    half = opt.copy_offset / 2
    sx, sy, sz = opt.building_size

    # Both copies index the same four textures: that is the doppelganger. Texture resolutions
    # (px per world unit) are about twice what the cameras resolve, against aliasing.
    extents = [(sx, sz), (sy, sz), (sy, sz), (sx, sy)]  # front, right, left, roof
    textures = [noise_texture(rng, extent, 200, 1.0) for extent in extents]
    quads = _box_quads((-half, 0.0), opt.building_size, 0, copy=0)
    quads += _box_quads((half, 0.0), opt.building_size, 0, copy=1)

    # Unique context: ground, back wall (the buildings' backs stand against it) and side walls.
    span, wall_y, wall_h = 15.0, sy / 2, 4.0
    context = [
        ((-span, -10, 0.0), (2 * span, 0, 0), (0, 10 + wall_y, 0), 1.0, 50),  # ground
        ((-span, wall_y, 0.0), (2 * span, 0, 0), (0, 0, wall_h), 0.9, 80),  # back wall
        ((-span, -10, 0.0), (0, 10 + wall_y, 0), (0, 0, wall_h), 0.8, 60),  # left wall
        ((span, wall_y, 0.0), (0, -10 - wall_y, 0), (0, 0, wall_h), 0.8, 60),  # right wall
    ]
    for origin, u, v, shade, px_per_unit in context:
        u, v = np.array(u, float), np.array(v, float)
        extent = (float(np.linalg.norm(u)), float(np.linalg.norm(v)))
        textures.append(noise_texture(rng, extent, px_per_unit, opt.context_contrast))
        quads.append(Quad(np.array(origin, float), u, v, len(textures) - 1, shade, CONTEXT))

    scene = Scene(opt, quads, textures)
    K = np.array(
        [
            [opt.focal_length, 0, opt.width / 2],
            [0, opt.focal_length, opt.height / 2],
            [0, 0, 1.0],
        ]
    )
    # The walk: a gentle arc with jittered height, so the camera centres are not collinear;
    # each camera turns part of the way towards the nearer building.
    walk = np.linspace(-opt.walk_half_length, opt.walk_half_length, opt.num_images)
    heights = 1.3 + 0.25 * rng.uniform(-1, 1, opt.num_images)
    for i, x in enumerate(walk):
        center = np.array([x, opt.street_y + 0.03 * x**2, heights[i]])
        # A smooth, copy_offset-periodic pull towards the nearer building's centre: zero in
        # front of a building and halfway between, so both copies are seen the same way.
        pull = -(half / np.pi) * np.sin(np.pi * (x + half) / half)
        look_x = x + opt.turn_towards_building * pull
        R = _look_at(center, np.array([look_x, 0.0, 1.0]))
        camera = Camera(f"street_{i:02d}.png", K, R, -R @ center, opt.width, opt.height)
        scene.cameras.append(camera)
    return scene
