"""An independent reading of a NAVSIM / OpenScene dataroot with plain `pickle` and numpy (no
NAVSIM package, no pwm code): cuts the logs into scenes as NAVSIM's `filter_scenes` does and
computes, per scene, what NAVSIM's agents get: the 8 future waypoints (x, y, heading) in the
current ego frame (`Scene.get_future_trajectory`), the driving command, the 8-value ego vector
(`EgoStatusFeatureBuilder`), the history poses, and the annotated agents of the current and
future frames moved into the current ego frame. pwm's integration test `navsim_reader`
compares this with `pwm data scenes`.

Usage:
  navsim_check.py ROOT SPLIT FILTER_YAML OUT.json
  navsim_check.py --redump PROTOCOL ROOT SPLIT DEST   re-pickle every log with numpy's own
                                                      pickling at PROTOCOL into DEST
"""
import json
import os
import pickle
import sys
from pathlib import Path

import numpy as np

NUM_WAYPOINTS = 8


def read_filter(path):
    """The flat `key: value` / `- item` YAML of NAVSIM scene filters (no PyYAML needed)."""
    out, key = {}, None
    for raw in Path(path).read_text().splitlines():
        line = raw.split(" #")[0].rstrip()
        if not line.strip():
            continue
        if line.lstrip().startswith("- "):
            out[key].append(line.lstrip()[2:].strip().strip("'\""))
            continue
        key, _, value = line.partition(":")
        value = value.strip().strip("'\"")
        out[key] = [] if value == "" else (None if value == "null" else value)
    return {
        "num_history_frames": int(out.get("num_history_frames", 4)),
        "num_future_frames": int(out.get("num_future_frames", 10)),
        "frame_interval": int(out["frame_interval"]) if out.get("frame_interval") not in (None, "") else None,
        "has_route": out.get("has_route", "true") == "true",
        "log_names": out.get("log_names"),
        "tokens": out.get("tokens"),
    }


def yaw(q):
    """pyquaternion's yaw_pitch_roll[0] of a (w, x, y, z) quaternion."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.arctan2(2 * (w * z - x * y), 1 - 2 * (y**2 + z**2))


def global_pose(frame):
    t = frame["ego2global_translation"]
    return np.array([t[0], t[1], yaw(frame["ego2global_rotation"])], dtype=np.float64)


def relative(origin, poses):
    """NAVSIM's convert_absolute_to_relative_se2_array."""
    theta = -origin[2]
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    rel = poses - origin[None, :]
    rel[:, :2] = rel[:, :2] @ rot.T
    rel[:, 2] = np.arctan2(np.sin(rel[:, 2]), np.cos(rel[:, 2]))
    return rel


def rotation(q):
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def agents(origin, frame):
    anns = frame.get("anns")
    if anns is None:
        return []
    pose = global_pose(frame)
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    centers = np.stack([pose[0] + c * boxes[:, 0] - s * boxes[:, 1], pose[1] + s * boxes[:, 0] + c * boxes[:, 1], boxes[:, 6] + pose[2]], axis=1)
    local = relative(origin, centers)
    l2e = rotation(frame.get("lidar2ego_rotation", [1.0, 0.0, 0.0, 0.0]))
    velocity = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3) @ l2e.T
    turn = pose[2] - origin[2]
    ct, st = np.cos(turn), np.sin(turn)
    out = []
    for i in range(len(boxes)):
        vx, vy = velocity[i, 0], velocity[i, 1]
        out.append({
            "track_token": anns["track_tokens"][i],
            "name": str(anns["gt_names"][i]),
            "center": [float(local[i, 0]), float(local[i, 1]), float(boxes[i, 2])],
            "size": [float(v) for v in boxes[i, 3:6]],
            "yaw": float(local[i, 2]),
            "velocity": [float(ct * vx - st * vy), float(st * vx + ct * vy)],
        })
    return out


def scenes(root, split, filt):
    h, n = filt["num_history_frames"], filt["num_history_frames"] + filt["num_future_frames"]
    interval = filt["frame_interval"] or n
    logs = sorted(p for p in (Path(root) / "navsim_logs" / split).iterdir() if p.suffix == ".pkl")
    if filt["log_names"] is not None:
        logs = [p for p in logs if p.stem in set(filt["log_names"])]
    tokens = set(filt["tokens"]) if filt["tokens"] is not None else None
    out = []
    for log in logs:
        with open(log, "rb") as f:
            frames = pickle.load(f)
        for start in range(0, len(frames), interval):
            window = frames[start:start + n]
            if len(window) < n:
                continue
            current = window[h - 1]
            if filt["has_route"] and len(current["roadblock_ids"]) == 0:
                continue
            if tokens is not None and current["token"] not in tokens:
                continue
            origin = global_pose(current)
            poses = np.array([global_pose(f) for f in window], dtype=np.float64)
            command = np.asarray(current["driving_command"])
            dyn = current["ego_dynamic_state"]
            out.append({
                "token": current["token"],
                "log_name": current["log_name"],
                "waypoints": relative(origin, poses[h:h + NUM_WAYPOINTS]).tolist(),
                "history_poses": relative(origin, poses[:h]).tolist(),
                "command": int(np.argmax(command)),
                "ego_vector": [float(v) for v in dyn[:2]] + [float(v) for v in dyn[2:4]] + [float(v) for v in command],
                "history_images": [f["cams"]["CAM_F0"]["data_path"] for f in window[:h]],
                "agents": [agents(origin, f) for f in window[h - 1:h + NUM_WAYPOINTS]],
            })
    return out


def redump(protocol, root, split, dest):
    src = Path(root) / "navsim_logs" / split
    dst = Path(dest) / "navsim_logs" / split
    dst.mkdir(parents=True, exist_ok=True)
    for log in sorted(src.glob("*.pkl")):
        with open(log, "rb") as f:
            frames = pickle.load(f)
        with open(dst / log.name, "wb") as f:
            pickle.dump(frames, f, protocol=protocol)
    blobs = Path(dest) / "sensor_blobs"
    if not blobs.exists():
        os.symlink(Path(root).resolve() / "sensor_blobs", blobs)


def main():
    if sys.argv[1] == "--redump":
        redump(int(sys.argv[2]), sys.argv[3], sys.argv[4], sys.argv[5])
        return
    root, split, filter_path, out_path = sys.argv[1:5]
    result = scenes(root, split, read_filter(filter_path))
    Path(out_path).write_text(json.dumps(result))
    print(f"{len(result)} scenes")


if __name__ == "__main__":
    main()
