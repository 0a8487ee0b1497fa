"""KITTI-metric evaluation at the scale of the Lyft test split.

Workload (fixed seed): 4,901 scans with about 15 ground truths and 50
detections each over Car / Pedestrian / Cyclist (jittered copies of the
ground truth, duplicates and false positives, many near real boxes).
Times

* rote.eval.kitti.evaluate_by_range: both overlap sets, BEV and 3D, R11 and
  R40, ranges 0-30 / 30-50 / 50-80 / 0-80 m (the paper's tables), split into
  validation, overlap (IoU) and matching time;
* the same with the "ignore" convention, and kitti.evaluate (difficulties,
  all four metrics);
* the batched overlap call against a Python loop calling rote.geometry.boxes.iou_bev
  and iou_3d once per scan (what a straightforward port would do).

    python benchmarks/bench_eval.py [--scans 4901] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from rote.eval import kitti
from rote.geometry import boxes

SIZES = {"Car": (3.9, 1.56, 1.6), "Pedestrian": (0.8, 1.75, 0.6), "Cyclist": (1.76, 1.74, 0.6)}


def make_scans(num_scans: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    names = np.array(list(SIZES))
    gts, dts = [], []
    for _ in range(num_scans):
        n = int(rng.integers(10, 21))
        cls = names[rng.choice(3, n, p=[0.6, 0.25, 0.15])]
        lhw = np.array([SIZES[c] for c in cls]) * rng.uniform(0.9, 1.1, (n, 3))
        z = rng.uniform(1, 90, n)
        loc = np.column_stack([rng.uniform(-0.7, 0.7, n) * z, rng.uniform(1.4, 1.9, n), z])
        ry = rng.uniform(-np.pi, np.pi, n)
        h_px = np.clip(700 / z * lhw[:, 1], 5, 300)
        x1 = rng.uniform(0, 1100, n)
        bbox = np.column_stack([x1, 180 - h_px / 2, x1 + h_px * 1.2, 180 + h_px / 2])
        gts.append(
            dict(
                name=cls,
                truncated=rng.choice([0.0, 0.1, 0.3, 0.6], n),
                occluded=rng.integers(0, 3, n) * 1.0,
                alpha=ry - np.arctan2(loc[:, 0], loc[:, 2]),
                bbox=bbox,
                dimensions=lhw,
                location=loc,
                rotation_y=ry,
            )
        )
        # Detections: most ground truths found (some twice), the rest false
        # positives, half of them next to a real box.
        found = np.flatnonzero(rng.random(n) < 0.85)
        found = np.concatenate([found, found[rng.random(len(found)) < 0.2]])
        m = 50 - len(found)
        near = rng.integers(0, n, m)
        fp_loc = np.where(
            rng.random((m, 1)) < 0.5,
            loc[near] + rng.normal(0, 2.0, (m, 3)),
            np.column_stack([rng.uniform(-40, 40, m), np.full(m, 1.6), rng.uniform(1, 90, m)]),
        )
        src = np.concatenate([found, near])
        d_loc = np.concatenate([loc[found] + rng.normal(0, 0.15, (len(found), 3)), fp_loc])
        d_cls = cls[src].copy()
        d_cls[len(found) :] = names[rng.choice(3, m, p=[0.6, 0.25, 0.15])]
        dts.append(
            dict(
                name=d_cls,
                alpha=np.concatenate([gts[-1]["alpha"][found], rng.uniform(-3, 3, m)]),
                bbox=bbox[src] + rng.normal(0, 3, (len(src), 4)),
                dimensions=lhw[src] * rng.uniform(0.92, 1.08, (len(src), 3)),
                location=d_loc,
                rotation_y=ry[src] + rng.normal(0, 0.1, len(src)),
                score=np.concatenate([rng.uniform(0.3, 1.0, len(found)), rng.uniform(0.0, 0.7, m)]),
            )
        )
    return gts, dts


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=4901)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args()

    (gts, dts), t_gen = timed(lambda: make_scans(args.scans))
    n_gt = sum(len(g["name"]) for g in gts)
    n_dt = sum(len(d["name"]) for d in dts)
    print(
        f"workload: {args.scans} scans, {n_gt} ground truths ({n_gt / args.scans:.1f}/scan), "
        f"{n_dt} detections ({n_dt / args.scans:.1f}/scan); made in {t_gen:.1f} s; "
        f"{os.cpu_count()} cores, threads={args.threads or 'all'}"
    )

    res, t = timed(lambda: kitti.evaluate_by_range(gts, dts, num_threads=args.threads))
    tm = res.timings
    print(
        f"\nevaluate_by_range (remove): {t:.2f} s total  = validation {tm['validate']:.2f} s"
        f" + IoU (BEV + 3D) {tm['overlaps']:.2f} s ({100 * tm['overlaps'] / t:.0f}%)"
        f" + matching {tm['matching']:.2f} s ({100 * tm['matching'] / t:.0f}%)"
        f"; 3 classes x 4 ranges x 2 metrics x 2 overlap sets = 48 curves, R11 and R40 each  [target < 10 s]"
    )
    print(res.table(recall_points=(40,)))

    res_i, t = timed(lambda: kitti.evaluate_by_range(gts, dts, convention="ignore", num_threads=args.threads))
    print(
        f"\nevaluate_by_range (ignore): {t:.2f} s (IoU {res_i.timings['overlaps']:.2f} s, "
        f"matching {res_i.timings['matching']:.2f} s)"
    )
    res_d, t = timed(lambda: kitti.evaluate(gts, dts, num_threads=args.threads))
    print(
        f"evaluate (easy/moderate/hard, bbox + BEV + 3D + AOS, 2 overlap sets): {t:.2f} s "
        f"(IoU {res_d.timings['overlaps']:.2f} s, matching {res_d.timings['matching']:.2f} s)"
    )
    print(
        f"  3D R40 moderate strict: Car {res_d.ap('3d', 'Car', 'moderate'):.2f}, "
        f"Pedestrian {res_d.ap('3d', 'Pedestrian', 'moderate'):.2f}, "
        f"Cyclist {res_d.ap('3d', 'Cyclist', 'moderate'):.2f}"
    )

    # Per-scan Python loop over the public IoU functions vs one batched call.
    def loop():
        out = []
        for g, d in zip(gts, dts):
            gb = np.column_stack(
                [
                    g["location"][:, 0],
                    g["location"][:, 2],
                    -g["location"][:, 1] + g["dimensions"][:, 1] / 2,
                    g["dimensions"][:, [0, 2, 1]],
                    -g["rotation_y"],
                ]
            )
            db = np.column_stack(
                [
                    d["location"][:, 0],
                    d["location"][:, 2],
                    -d["location"][:, 1] + d["dimensions"][:, 1] / 2,
                    d["dimensions"][:, [0, 2, 1]],
                    -d["rotation_y"],
                ]
            )
            out.append(
                (boxes.iou_bev(db, gb, num_threads=args.threads), boxes.iou_3d(db, gb, num_threads=args.threads))
            )
        return out

    per_scan, t_loop = timed(loop)
    check = np.concatenate([b.ravel() for b, _ in per_scan])
    from rote import _core

    gc = np.array([len(g["name"]) for g in gts])
    dc = np.array([len(d["name"]) for d in dts])
    cam = lambda annos: np.concatenate(
        [np.column_stack([a["location"], a["dimensions"], a["rotation_y"]]) for a in annos]
    )  # noqa: E731
    g_all, d_all = cam(gts), cam(dts)
    (bev, _), t_batch = timed(
        lambda: _core.eval_camera_box_overlaps(g_all, d_all, gc, dc, True, True, args.threads or 0)
    )
    print(
        f"\nIoU of all scans: one batched C++ call {t_batch:.3f} s vs. a Python loop of per-scan "
        f"iou_bev + iou_3d calls {t_loop:.2f} s ({t_loop / t_batch:.0f}x); max |difference| "
        f"{np.abs(bev - check).max():.1e}"
    )


if __name__ == "__main__":
    main()
