"""VAD's open-loop collision check, line by line from its reference code, for the differential
tests (tools/world/tests/world/vad_reference.rs).

Source: hustvl/VAD, projects/mmdet3d_plugin/VAD/planner/metric_stp3.py (PlanningMetric:
__init__, gen_dx_bx, calculate_birds_eye_view_parameters, _get_poly_region_in_image,
get_birds_eye_view_label, evaluate_single_coll, evaluate_coll) and VAD.py
(compute_planner_metric_stp3: occupancy = segmentation | pedestrian). The torch tensors of the
original are float32; they are float32 NumPy arrays here, with the same dtype promotions
(float32 / float32 stays float32; float32 + int64 array becomes float64). Everything else is
VAD's own arithmetic, in its order, with OpenCV's cv2.fillPoly and skimage's polygon.

Input (JSON on stdin), in the project's ego frame (x forward, y left); VAD's LiDAR frame is
x right, y forward, so a point (x, y) is (-y, x) there and a heading turns by +pi/2:
  {"boxes": [[x, y, yaw, length, width], ...],         -> corners and painted cells per box
   "quads": [[[x, y] * 4], ...],                        -> cv2.fillPoly of integer points
   "frames": [{"gt": [[x, y]*6], "plan": [[x, y]*6],
               "objects": [[[x, y, yaw, length, width, cls], ...] * 6]}]}
                                                        -> per-step collision flags
Output (JSON on stdout): {"ego_rc": [[r, c], ...], "boxes": [{"corners": ..., "cells": [...]}],
  "quads": [[cells]], "frames": [[flag * 6]]}, cells as runs of flat indices row * 200 + col:
  [start, length, start, length, ...] (the painted cells, exactly; as a list of every index the
  answer for 6,000 polygons was 83 MB of JSON and most of the test's time).
"""
import json
import sys

import cv2
import numpy as np
from skimage.draw import polygon

ego_width, ego_length = 1.85, 4.084
X_BOUND = [-50.0, 50.0, 0.5]
Y_BOUND = [-50.0, 50.0, 0.5]
Z_BOUND = [-10.0, 10.0, 20.0]

# gen_dx_bx / calculate_birds_eye_view_parameters (torch.Tensor / torch.tensor: float32)
dx = np.array([row[2] for row in [X_BOUND, Y_BOUND, Z_BOUND]], dtype=np.float32)[:2]
bx = np.array([row[0] + row[2] / 2.0 for row in [X_BOUND, Y_BOUND, Z_BOUND]], dtype=np.float32)[:2]
bev_resolution = np.array([row[2] for row in [X_BOUND, Y_BOUND, Z_BOUND]], dtype=np.float32)
bev_start_position = np.array([row[0] + row[2] / 2.0 for row in [X_BOUND, Y_BOUND, Z_BOUND]], dtype=np.float32)
bev_dimension = np.array([(row[1] - row[0]) / row[2] for row in [X_BOUND, Y_BOUND, Z_BOUND]], dtype=np.int64)
W, H = ego_width, ego_length


def get_poly_region_in_image(param):
    lidar2cv_rot = np.array([[1, 0], [0, -1]])
    x_a, y_a, yaw_a, agent_length, agent_width = param
    trans_a = np.array([[x_a, y_a]]).T
    rot_mat_a = np.array([[np.cos(yaw_a), -np.sin(yaw_a)],
                          [np.sin(yaw_a), np.cos(yaw_a)]])
    agent_corner = np.array([
        [agent_length / 2, -agent_length / 2, -agent_length / 2, agent_length / 2],
        [agent_width / 2, agent_width / 2, -agent_width / 2, -agent_width / 2]])
    agent_corner_lidar = np.matmul(rot_mat_a, agent_corner) + trans_a
    agent_corner_cv2 = (np.matmul(lidar2cv_rot, agent_corner_lidar)
                        - bev_start_position[:2, None] + bev_resolution[:2, None] / 2.0).T / bev_resolution[:2]
    return np.round(agent_corner_cv2).astype(np.int32)


def lidar_param(box):
    x, y, yaw, length, width = box[:5]
    return [-y, x, yaw + np.pi / 2, length, width]


def ego_rc():
    pts = np.array([
        [-H / 2. + 0.5, W / 2.],
        [H / 2. + 0.5, W / 2.],
        [H / 2. + 0.5, -W / 2.],
        [-H / 2. + 0.5, -W / 2.],
    ])
    pts = (pts - bx) / dx
    pts[:, [0, 1]] = pts[:, [1, 0]]
    rr, cc = polygon(pts[:, 1], pts[:, 0])
    return np.concatenate([rr[:, None], cc[:, None]], axis=-1)


RC = ego_rc()


def evaluate_single_coll(traj, segmentation):
    """traj: float32 (n_future, 2) in the LiDAR frame; segmentation (n_future, 200, 200)."""
    n_future, _ = traj.shape
    trajs = traj.reshape(n_future, 1, 2)
    trajs_ = trajs.copy()
    trajs_[:, :, [0, 1]] = trajs_[:, :, [1, 0]]
    trajs_ = trajs_ / dx
    trajs_ = trajs_ + RC
    r = (bev_dimension[0] - trajs_[:, :, 0]).astype(np.int32)
    r = np.clip(r, 0, bev_dimension[0] - 1)
    c = trajs_[:, :, 1].astype(np.int32)
    c = np.clip(c, 0, bev_dimension[1] - 1)
    collision = np.full(n_future, False)
    for t in range(n_future):
        rr = r[t]
        cc = c[t]
        I = np.logical_and(
            np.logical_and(rr >= 0, rr < bev_dimension[0]),
            np.logical_and(cc >= 0, cc < bev_dimension[1]),
        )
        collision[t] = np.any(segmentation[t, rr[I], cc[I]])
    return collision


def runs(img):
    """The painted cells of img as [start, length, ...] over flat indices, in order."""
    cells = np.flatnonzero(img)
    if cells.size == 0:
        return []
    gaps = np.flatnonzero(np.diff(cells) != 1)
    starts = np.concatenate([cells[:1], cells[gaps + 1]])
    ends = np.concatenate([cells[gaps], cells[-1:]])
    return np.stack([starts, ends - starts + 1], axis=1).ravel().tolist()


def to_lidar_traj(points):
    return np.array([[-y, x] for x, y in points], dtype=np.float32)


def main():
    req = json.load(sys.stdin)
    out = {"ego_rc": RC.tolist(), "boxes": [], "quads": [], "frames": []}
    for box in req.get("boxes", []):
        corners = get_poly_region_in_image(lidar_param(box))
        img = np.zeros((bev_dimension[0], bev_dimension[1]))
        cv2.fillPoly(img, [corners], 1.0)
        out["boxes"].append({"corners": corners.tolist(), "cells": runs(img)})
    for quad in req.get("quads", []):
        img = np.zeros((bev_dimension[0], bev_dimension[1]))
        cv2.fillPoly(img, [np.array(quad, dtype=np.int32)], 1.0)
        out["quads"].append(runs(img))
    for frame in req.get("frames", []):
        T = len(frame["objects"])
        segmentation = np.zeros((T, bev_dimension[0], bev_dimension[1]))
        pedestrian = np.zeros((T, bev_dimension[0], bev_dimension[1]))
        for t in range(T):
            for obj in frame["objects"][t]:
                poly_region = get_poly_region_in_image(lidar_param(obj))
                if obj[5] == "vehicle":
                    cv2.fillPoly(segmentation[t], [poly_region], 1.0)
                if obj[5] == "pedestrian":
                    cv2.fillPoly(pedestrian[t], [poly_region], 1.0)
        occupancy = np.logical_or(segmentation, pedestrian)
        gt_box_coll = evaluate_single_coll(to_lidar_traj(frame["gt"]), occupancy)
        box_coll = evaluate_single_coll(to_lidar_traj(frame["plan"]), occupancy)
        # evaluate_coll: obj_box_coll_sum[ti[m2]] += box_coll[ti[m2]], m2 = not gt_box_coll
        out["frames"].append(np.logical_and(box_coll, np.logical_not(gt_box_coll)).tolist())
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
