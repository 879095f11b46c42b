"""A pycolmap reconstruction reduced to numpy arrays, for the conflict scorer.

Image rows are 0..N-1; observations are stored image by image (row k observes
``obs[starts[k]:starts[k + 1]]``), so one image's points are a slice, never a search.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class ModelView:
    """One reconstruction reduced to arrays; image rows are 0..N-1 of ``image_ids``."""

    image_ids: np.ndarray  # (N,) COLMAP image ids
    cam_from_world: np.ndarray  # (N, 3, 4)
    cameras: list  # pycolmap.Camera per row (img_from_cam)
    sizes: np.ndarray  # (N, 2) width, height
    obs_image: np.ndarray  # (O,) image row of every observation
    obs_point: np.ndarray  # (O,) dense point index
    obs_xy: np.ndarray  # (O, 2)
    xyz: np.ndarray  # (P, 3)
    keypoint_point: dict  # image row -> (num_keypoints,) dense point index or -1
    starts: np.ndarray  # (N + 1,): image row k observes obs[starts[k]:starts[k + 1]]
    # image row -> (num_keypoints, 2) every keypoint's position, read on first use (None: no
    # source, as for a view built from arrays)
    keypoint_source: Callable[[int], np.ndarray] | None = None
    # Each row's image name (None: unknown, as for a view built from arrays): the capture
    # order that step 2's sequence candidates follow.
    names: tuple[str, ...] | None = None

    @classmethod
    def from_reconstruction(cls, rec) -> ModelView:
        image_ids = np.array(sorted(rec.reg_image_ids()), dtype=np.int64)
        row = {int(i): k for k, i in enumerate(image_ids.tolist())}
        point_ids = np.array(sorted(rec.points3D), dtype=np.int64)
        dense = {int(p): k for k, p in enumerate(point_ids.tolist())}
        xyz = np.array([rec.points3D[int(p)].xyz for p in point_ids]).reshape(-1, 3)
        obs_image, obs_point, obs_xy, keypoint_point = [], [], [], {}
        cams, poses, sizes = [], [], []
        for image_id in image_ids.tolist():
            image = rec.images[image_id]
            camera = rec.cameras[image.camera_id]
            cams.append(camera)
            sizes.append((camera.width, camera.height))
            poses.append(image.cam_from_world().matrix())
            idx = np.asarray(image.get_observation_point2D_idxs(), dtype=np.int64)
            kp = np.full(len(image.points2D), -1, dtype=np.int64)
            points2D = [image.points2D[int(k)] for k in idx]
            ids = [dense[q.point3D_id] for q in points2D]
            kp[idx] = ids
            keypoint_point[row[image_id]] = kp
            obs_image.append(np.full(len(idx), row[image_id], dtype=np.int64))
            obs_point.append(np.asarray(ids, dtype=np.int64))
            obs_xy.append(np.array([q.xy for q in points2D], dtype=np.float64).reshape(-1, 2))
        return cls(
            image_ids=image_ids,
            cam_from_world=np.stack(poses),
            cameras=cams,
            sizes=np.array(sizes, dtype=np.float64),
            obs_image=np.concatenate(obs_image),
            obs_point=np.concatenate(obs_point),
            obs_xy=np.concatenate(obs_xy).reshape(-1, 2),
            xyz=xyz,
            keypoint_point=keypoint_point,
            starts=np.concatenate([[0], np.cumsum([len(o) for o in obs_point])]),
            keypoint_source=lambda k: np.array(
                [q.xy for q in rec.images[int(image_ids[k])].points2D], dtype=np.float64
            ).reshape(-1, 2),
            names=tuple(rec.images[i].name for i in image_ids.tolist()),
        )

    @property
    def num_images(self) -> int:
        return int(self.image_ids.size)

    def camera_centers(self) -> np.ndarray:
        """(N, 3) every image's projection centre in world coordinates."""
        rotation, translation = self.cam_from_world[:, :, :3], self.cam_from_world[:, :, 3]
        return -np.einsum("nji,nj->ni", rotation, translation)

    def outside_frame(self) -> np.ndarray:
        """Which observations lie outside their camera's frame (0 <= x < width, 0 <= y <
        height): a camera whose size is not its images' (a camera shared by images of several
        sizes, or recorded before they were resized). pycolmap maps them all the same."""
        return ~in_frame(self.obs_xy, self.sizes[self.obs_image])

    def obs_xy_in_frame(self) -> np.ndarray:
        """Every observation's position, those outside their camera's frame moved to its
        nearest edge (a grid of the frame's cells can place each of them)."""
        size = self.sizes[self.obs_image]
        return np.clip(self.obs_xy, 0.0, np.nextafter(size, 0.0))

    def observations(self, row: int) -> slice:
        return slice(int(self.starts[row]), int(self.starts[row + 1]))

    def project(
        self,
        row: int,
        points: np.ndarray,
        cam_from_world: np.ndarray | None = None,
        inside_only: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions and depths of ``points`` in image ``row``; NaN behind the camera or
        (``inside_only``) outside the image. ``cam_from_world`` (3 x 4): the pose to project
        from instead of the registered one (step 7's better pose)."""
        if len(points) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        pose = self.cam_from_world[row] if cam_from_world is None else cam_from_world
        cam = points @ pose[:, :3].T + pose[:, 3]
        out = np.full((len(points), 2), np.nan)
        front = cam[:, 2] > 1e-6
        if front.any():
            xy = np.asarray(self.cameras[row].img_from_cam(cam[front]), dtype=np.float64)
            keep = np.flatnonzero(front)
            if inside_only:
                inside = in_frame(xy, self.sizes[row])
                keep, xy = keep[inside], xy[inside]
            out[keep] = xy
        depth = np.where(np.isfinite(out[:, 0]), cam[:, 2], np.nan)
        return out, depth


def in_frame(xy: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Which pixel positions ``xy`` (N, 2) lie in a frame of ``size`` (width, height; one, or
    one per position): 0 <= x < width and 0 <= y < height."""
    return np.all((xy >= 0) & (xy < size), axis=1)


def cell_index(xy: np.ndarray, size: float, cells_w: int) -> np.ndarray:
    return (xy[:, 1] // size).astype(np.int64) * cells_w + (xy[:, 0] // size).astype(np.int64)
