"""Summary statistics of a dataset: what differs between domains.

Measured from the files (a sample of scans), not taken from the generator's
settings, so the same numbers can be compared with a real dataset.
"""

from __future__ import annotations

import numpy as np

from .kitti import POINT_CLASS_IDS

RANGES = ((0.0, 30.0), (30.0, 50.0), (50.0, 80.0))


def dataset_stats(ds, max_scans: int = 60) -> dict:
    """Statistics over up to `max_scans` scans spread evenly over `ds`:
    points per scan, beams (distinct elevation angles), sensor height (from
    the road returns, where point labels exist), label counts and box sizes
    per class, and the median points per car by range."""
    n = len(ds)
    pick = np.unique(np.linspace(0, n - 1, min(n, max_scans)).round().astype(int))
    pts_per_scan, beams, heights = [], [], []
    sizes = {}
    counts = {}
    car_points = {r: [] for r in RANGES}
    for i in pick:
        fid = ds.frame_ids[i]
        pts = ds.points(fid)
        pts_per_scan.append(len(pts))
        el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        # Returns of one beam share an elevation up to the sensor's tiny attitude noise.
        beams.append(len(np.unique(np.round(el[np.hypot(pts[:, 0], pts[:, 1]) < 20], 1))))
        if ds.has("label_2") and ds.path("label_2", fid).is_file():
            boxes, names = ds.boxes(fid)
            for name in np.unique(names):
                sel = names == name
                sizes.setdefault(str(name), []).append(boxes[sel, 3:6])
                counts[str(name)] = counts.get(str(name), 0) + int(sel.sum())
        if ds.has("point_labels") and ds.path("point_labels", fid).is_file():
            cls, inst = ds.point_labels(fid)
            road = cls == POINT_CLASS_IDS["road"]
            near = road & (np.hypot(pts[:, 0], pts[:, 1]) < 15)
            if near.any():
                heights.append(-float(np.median(pts[near, 2])))
            car = cls == POINT_CLASS_IDS["Car"]
            if car.any():
                ids, first, num = np.unique(inst[car], return_index=True, return_counts=True)
                cp = pts[car]
                for j, k in enumerate(ids):
                    d = float(np.hypot(*cp[inst[car] == k][:, :2].mean(axis=0)))
                    for lo, hi in RANGES:
                        if lo < d <= hi:
                            car_points[(lo, hi)].append(int(num[j]))
    out = {
        "scans": n,
        "sampled_scans": len(pick),
        "points_per_scan": float(np.mean(pts_per_scan)),
        "beams": int(np.median(beams)),
        "sensor_height": float(np.median(heights)) if heights else None,
        "labels_per_scan": {k: v / len(pick) for k, v in counts.items()},
        "box_size": {},
        "car_points_by_range": {f"{lo:g}-{hi:g}": (float(np.median(v)) if v else None) for (lo, hi), v in
                                car_points.items()},
    }
    for name, arrs in sizes.items():
        a = np.concatenate(arrs)
        out["box_size"][name] = {"mean": a.mean(axis=0).round(3).tolist(), "std": a.std(axis=0).round(3).tolist()}
    return out


def format_stats(s: dict) -> str:
    lines = [f"  {s['points_per_scan']:,.0f} points per scan, {s['beams']} beams"
             + (f", sensor {s['sensor_height']:.2f} m above the road" if s["sensor_height"] else "")
             + f" (from {s['sampled_scans']} of {s['scans']} scans)"]
    for name, b in sorted(s["box_size"].items()):
        m, sd = b["mean"], b["std"]
        lines.append(f"  {name:<10} {s['labels_per_scan'][name]:5.1f} labels/scan, box l x w x h "
                     f"{m[0]:.2f} x {m[1]:.2f} x {m[2]:.2f} m (std {sd[0]:.2f} {sd[1]:.2f} {sd[2]:.2f})")
    cp = s["car_points_by_range"]
    if any(v is not None for v in cp.values()):
        lines.append("  points per car (median): " + ", ".join(
            f"{k} m: {'-' if v is None else f'{v:.0f}'}" for k, v in cp.items()))
    return "\n".join(lines)
