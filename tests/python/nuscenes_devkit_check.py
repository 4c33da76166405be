"""Open a nuScenes-layout dataroot with the official nuscenes-devkit and dump, per CAM_FRONT
keyframe, the ego pose and every annotation box (global and in the ego frame) to JSON.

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


def main() -> None:
    dataroot, version, out_path = sys.argv[1], sys.argv[2], sys.argv[3]
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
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
            })
            token = sample["next"]
    with open(out_path, "w") as f:
        json.dump({"n_samples": len(nusc.sample), "n_sample_data": len(nusc.sample_data), "samples": samples}, f)
    print(f"dumped {len(samples)} samples")


if __name__ == "__main__":
    main()
