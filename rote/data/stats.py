"""Summary statistics of a dataset: what differs between domains.

Measured from the files (a sample of scans), not taken from the generator's
settings, so the same numbers can be compared with a real dataset.
"""

from __future__ import annotations

import numpy as np

from rote.data.kitti import POINT_CLASS_IDS

RANGES = ((0.0, 15.0), (15.0, 30.0), (30.0, 50.0), (50.0, 80.0))


def dataset_stats(ds, max_scans: int = 60) -> dict:
    """Statistics over up to `max_scans` scans spread evenly over `ds`:
    points per scan, beams (distinct elevation angles), sensor height (from
    the road returns, where point labels exist), label counts and box sizes
    per class, and the median points per car by range."""
    n = len(ds)
    pick = np.unique(np.linspace(0, n - 1, min(n, max_scans)).round().astype(int))
    pts_per_scan, beams, heights, road_beams = [], [], [], []
    sizes = {}
    counts = {}
    car_points = {r: [] for r in RANGES}
    for i in pick:
        fid = ds.frame_ids[i]
        pts = ds.points(fid)
        pts_per_scan.append(len(pts))
        el = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
        # Returns of one beam share an elevation up to the sensor's tiny
        # attitude noise; count the distinct ones (rounded to 0.1 degree).
        rounded = np.round(el, 1)
        beams.append(len(np.unique(rounded)))
        if ds.has("label_2") and ds.path("label_2", fid).is_file():
            boxes, names = ds.boxes(fid)
            for name in np.unique(names):
                sel = names == name
                sizes.setdefault(str(name), []).append(boxes[sel, 3:6])
                counts[str(name)] = counts.get(str(name), 0) + int(sel.sum())
        if ds.has("point_labels") and ds.path("point_labels", fid).is_file():
            cls, inst = ds.point_labels(fid)
            road = cls == POINT_CLASS_IDS["road"]
            rng2d = np.hypot(pts[:, 0], pts[:, 1])
            near = road & (rng2d < 15)
            if near.any():
                heights.append(-float(np.median(pts[near, 2])))
            # Ground sampling: how many beams reach the road within 20 m.
            road_beams.append(len(np.unique(rounded[road & (rng2d < 20)])))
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
        "road_beams_20m": int(np.median(road_beams)) if road_beams else None,
        "labels_per_scan": {k: v / len(pick) for k, v in counts.items()},
        "box_size": {},
        "car_points_by_range": {
            f"{lo:g}-{hi:g}": (float(np.median(v)) if v else None) for (lo, hi), v in car_points.items()
        },
    }
    for name, arrs in sizes.items():
        a = np.concatenate(arrs)
        out["box_size"][name] = {"mean": a.mean(axis=0).round(3).tolist(), "std": a.std(axis=0).round(3).tolist()}
    return out


def format_stats(s: dict) -> str:
    lines = [
        f"  {s['points_per_scan']:,.0f} points per scan, {s['beams']} beams"
        + (f" ({s['road_beams_20m']} reach the road within 20 m)" if s.get("road_beams_20m") else "")
        + (f", sensor {s['sensor_height']:.2f} m above the road" if s["sensor_height"] else "")
        + f" (from {s['sampled_scans']} of {s['scans']} scans)"
    ]
    for name, b in sorted(s["box_size"].items()):
        m, sd = b["mean"], b["std"]
        lines.append(
            f"  {name:<10} {s['labels_per_scan'][name]:5.1f} labels/scan, box l x w x h "
            f"{m[0]:.2f} x {m[1]:.2f} x {m[2]:.2f} m (std {sd[0]:.2f} {sd[1]:.2f} {sd[2]:.2f})"
        )
    cp = s["car_points_by_range"]
    if any(v is not None for v in cp.values()):
        lines.append(
            "  points per car (median): "
            + ", ".join(f"{k} m: {'-' if v is None else f'{v:.0f}'}" for k, v in cp.items())
        )
    return "\n".join(lines)


def aligned_iou(size_a, size_b, bev: bool = False) -> np.ndarray:
    """IoU of boxes with the same centre and heading and sizes (l, w, h):
    the best a detector that gets everything but the size right can score."""
    a = np.asarray(size_a, float).reshape(-1, 3)
    b = np.asarray(size_b, float).reshape(-1, 3)
    k = 2 if bev else 3
    inter = np.prod(np.minimum(a[:, :k], b[:, :k]), axis=1)
    return inter / (np.prod(a[:, :k], axis=1) + np.prod(b[:, :k], axis=1) - inter)


def size_shift(source_mean, target_sizes, threshold: float = 0.7) -> dict:
    """How a box of the source domain's mean car size, perfectly placed on
    each target car, fares: mean 3D / BEV IoU and the share of target cars it
    would match at `threshold` (KITTI's car IoU)."""
    t = np.asarray(target_sizes, float).reshape(-1, 3)
    iou3 = aligned_iou(np.broadcast_to(source_mean, t.shape), t)
    iou2 = aligned_iou(np.broadcast_to(source_mean, t.shape), t, bev=True)
    return {
        "mean_iou_3d": float(iou3.mean()),
        "mean_iou_bev": float(iou2.mean()),
        "match_3d": float(np.mean(iou3 >= threshold)),
        "match_bev": float(np.mean(iou2 >= threshold)),
    }


def car_sizes(ds, max_scans: int = 200) -> np.ndarray:
    """(K, 3) l, w, h of the Car labels of up to `max_scans` scans."""
    n = len(ds)
    pick = np.unique(np.linspace(0, n - 1, min(n, max_scans)).round().astype(int))
    out = [ds.boxes(ds.frame_ids[i], classes=("Car",))[0][:, 3:6] for i in pick]
    return np.concatenate(out) if out else np.zeros((0, 3))


def compare(roots, names=None, plot=None) -> str:
    """Statistics of several datasets side by side, plus the size shift of
    every pair (the first is the source); optionally a PNG of the car-size
    and points-per-car distributions."""
    from rote.data.dataset import KittiDataset

    dss = [KittiDataset(r) for r in roots]
    names = names or [str(r) for r in roots]
    lines = []
    sizes = [car_sizes(ds) for ds in dss]
    for name, ds in zip(names, dss):
        lines.append(f"{name}:")
        lines.append(format_stats(dataset_stats(ds)))
    src = sizes[0].mean(axis=0)
    for name, sz in zip(names[1:], sizes[1:]):
        sh = size_shift(src, sz)
        back = size_shift(sz.mean(axis=0), sizes[0])
        lines.append(
            f"{names[0]} -> {name}: a box of the source's mean car size ({src[0]:.2f} x {src[1]:.2f} x "
            f"{src[2]:.2f} m) placed exactly on each target car: mean IoU 3D {sh['mean_iou_3d']:.2f} "
            f"(BEV {sh['mean_iou_bev']:.2f}); matches {sh['match_3d']:.0%} of the target cars at 3D IoU 0.7 "
            f"(BEV {sh['match_bev']:.0%}); the reverse direction matches {back['match_3d']:.0%}"
        )
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 3, figsize=(15, 4))
        every = np.concatenate(sizes)
        for k, (ax, label) in enumerate(zip(axes, ("length", "width", "height"))):
            bins = np.linspace(every[:, k].min(), every[:, k].max(), 25)  # shared bins: comparable bars
            for name, sz in zip(names, sizes):
                ax.hist(sz[:, k], bins=bins, alpha=0.5, density=True, label=name)
            ax.set_xlabel(f"car {label} (m)")
        axes[0].legend()
        fig.suptitle("Car box sizes per domain (labels)")
        fig.tight_layout()
        fig.savefig(plot, dpi=100)
        plt.close(fig)
        lines.append(f"wrote {plot}")
    return "\n".join(lines)


def _main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m rote.data.stats", description="Compare KITTI-layout datasets (the first is the source domain)."
    )
    ap.add_argument("roots", nargs="+")
    ap.add_argument("--plot", default=None, help="PNG of the car-size distributions")
    args = ap.parse_args(argv)
    print(compare(args.roots, plot=args.plot))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
