"""Models built from numpy arrays with real pycolmap cameras: cameras looking at a point, every
image observing every point (keypoint k of every image is point k)."""

from __future__ import annotations

import numpy as np

from xdg_filter.demo.scene import _look_at as look_at
from xdg_filter.scorers.model_view import ModelView


def array_view(camera, centers, points, forward=None) -> ModelView:
    """Cameras at ``centers`` looking at the origin (or along ``forward``); keypoint k of every
    image is point k, and every image observes every point (a model where every inlier can be
    carried)."""
    poses, keypoints = [], []
    for center in centers:
        center = np.asarray(center, float)
        R = look_at(center, np.zeros(3) if forward is None else center + forward)
        pose = np.hstack([R, (-R @ center)[:, None]])
        poses.append(pose)
        cam = points @ R.T + pose[:, 3]
        keypoints.append(np.asarray(camera.img_from_cam(cam), dtype=np.float64))
    n, num = len(centers), len(points)
    return ModelView(
        image_ids=np.arange(1, n + 1, dtype=np.int64),
        cam_from_world=np.stack(poses),
        cameras=[camera] * n,
        sizes=np.tile([float(camera.width), float(camera.height)], (n, 1)),
        obs_image=np.repeat(np.arange(n), num),
        obs_point=np.tile(np.arange(num), n),
        obs_xy=np.concatenate(keypoints),
        xyz=points,
        keypoint_point={k: np.arange(num, dtype=np.int64) for k in range(n)},
        starts=np.arange(n + 1, dtype=np.int64) * num,
        keypoint_source=lambda row: keypoints[row],
    )
