"""Load a nuScenes dataroot with the official devkit (nuscenes-devkit, pinned in
requirements.txt) and print, per key-frame sample in scene order, what the devkit reads: the
LIDAR_TOP ego pose, every annotation's box (NuScenes.get_box) and velocity
(NuScenes.box_velocity). Used by tools/world/tests/world/nuscenes_devkit.rs.

usage: nuscenes_roundtrip.py DATAROOT VERSION  ->  JSON on stdout
"""
import json
import math
import sys

from nuscenes.nuscenes import NuScenes
from pyquaternion import Quaternion


def num(v):
    v = float(v)
    return None if math.isnan(v) else v


def main():
    dataroot, version = sys.argv[1], sys.argv[2]
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    out = []
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            boxes = []
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                box = nusc.get_box(ann_token)
                v = nusc.box_velocity(ann_token)
                boxes.append({
                    "instance": ann["instance_token"], "category": ann["category_name"],
                    "x": box.center[0], "y": box.center[1], "yaw": box.orientation.yaw_pitch_roll[0],
                    "w": box.wlh[0], "l": box.wlh[1], "vx": num(v[0]), "vy": num(v[1]),
                })
            out.append({
                "scene": scene["name"], "token": token, "timestamp": sample["timestamp"],
                "channel": sd["channel"],
                "ego": [pose["translation"][0], pose["translation"][1], Quaternion(pose["rotation"]).yaw_pitch_roll[0]],
                "boxes": boxes,
            })
            token = sample["next"]
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
