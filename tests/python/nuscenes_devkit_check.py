"""Open a nuScenes-layout dataroot with the official nuscenes-devkit and dump, per CAM_FRONT
keyframe, the ego pose, every annotation box (global and in the ego frame) and, where the
dataroot has the CAN bus expansion, the ego motion its `pose` messages give at the keyframe (read
with the devkit's `NuScenesCanBus`; the latest message at or before the keyframe's ego-pose
timestamp within 50 ms, turned into the keyframe's frame by rotation_rate.z times the lag) to JSON.

Used by pwm's Rust integration test `nuscenes_devkit` to cross-check pwm's reader against the
devkit. Usage: nuscenes_devkit_check.py DATAROOT VERSION OUT.json
Exit code 3 means the devkit is not importable (the test then skips with a message).
"""
import json
import sys

try:
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points
    import numpy as np
except ImportError as e:  # pragma: no cover - environment dependent
    print(f"nuscenes-devkit not importable: {e}", file=sys.stderr)
    sys.exit(3)


MAX_LAG_US = 50_000


def can_bus(dataroot):
    """The devkit's CAN bus API on `dataroot`, or None without the expansion."""
    try:
        from nuscenes.can_bus.can_bus_api import NuScenesCanBus
        return NuScenesCanBus(dataroot=dataroot)
    except Exception:  # no can_bus/ folder (or an older devkit)
        return None


def can_motion(can, scene_name, t_us):
    """[vx, vy, ax, ay, yaw_rate] in the ego frame at `t_us`, or None."""
    if can is None:
        return None
    try:
        msgs = sorted(can.get_messages(scene_name, "pose", print_warnings=False), key=lambda m: m["utime"])
    except Exception:  # blacklisted scene or no file
        return None
    before = [m for m in msgs if m["utime"] <= t_us]
    if not before or t_us - before[-1]["utime"] > MAX_LAG_US:
        return None
    m = before[-1]
    w = m["rotation_rate"][2]
    a = w * (t_us - m["utime"]) * 1e-6
    c, s = np.cos(a), np.sin(a)
    turn = lambda v: [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
    return turn(m["vel"]) + turn(m["accel"]) + [w]


def main() -> None:
    dataroot, version, out_path = sys.argv[1], sys.argv[2], sys.argv[3]
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    can = can_bus(dataroot)
    samples = []
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            q_ego = Quaternion(pose["rotation"])
            boxes = []
            for ann_token in sample["anns"]:
                box = nusc.get_box(ann_token)
                ann = nusc.get("sample_annotation", ann_token)
                glob = {"center": list(box.center), "wlh": list(box.wlh), "yaw": box.orientation.yaw_pitch_roll[0]}
                # Into the ego frame, as the devkit's get_sample_data does.
                box.translate(-np.array(pose["translation"], dtype=float))
                box.rotate(q_ego.inverse)
                boxes.append({
                    "instance_token": ann["instance_token"],
                    "category_name": ann["category_name"],
                    "global": glob,
                    "ego": {"center": list(box.center), "yaw": box.orientation.yaw_pitch_roll[0]},
                })
            # Boxes in the camera frame, projected with the stored intrinsics (checks calibration).
            _, cam_boxes, K = nusc.get_sample_data(sd["token"], box_vis_level=BoxVisibility.ANY)
            pixels = []
            for b in cam_boxes:
                uv = view_points(b.center.reshape(3, 1), np.array(K), normalize=True)
                pixels.append({"instance_token": nusc.get("sample_annotation", b.token)["instance_token"],
                               "pixel": [float(uv[0, 0]), float(uv[1, 0])]})
            samples.append({
                "camera_pixels": pixels,
                "token": token,
                "scene": scene["name"],
                "timestamp": sample["timestamp"],
                "cam_front_file": sd["filename"],
                "ego_translation": pose["translation"],
                "ego_yaw": q_ego.yaw_pitch_roll[0],
                "boxes": boxes,
                "can_motion": can_motion(can, scene["name"], pose["timestamp"]),
            })
            token = sample["next"]
    with open(out_path, "w") as f:
        json.dump({"n_samples": len(nusc.sample), "n_sample_data": len(nusc.sample_data), "samples": samples}, f)
    print(f"dumped {len(samples)} samples")


if __name__ == "__main__":
    main()
