"""The slow, obvious references the tests compare rote's C++ core with.

Shared by the example-based tests (tests/test_*.py) and the property-based
ones (tests/test_properties_*.py). Each function is the documented rule
written out directly in numpy / torch / shapely / Python loops, with no
shortcut taken from the implementation it checks.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def Polygon(points):  # shapely is a test extra; imported where a reference needs it
    from shapely.geometry import Polygon as _Polygon

    return _Polygon(points)


# ----------------------------------------------------------------------
# Neighbour search (rote.RadiusGrid, rote.KDTree): float32-rounded
# coordinates, float64 distances summed dx*dx + dy*dy + dz*dz, strict d2 <
# r*r.
# (from tests/test_neighbors.py)


def ref_sq_dists(points, queries) -> np.ndarray:
    """(Q, N) float64 squared distances, exactly as the documented test computes them."""
    p = np.asarray(points)[:, :3].astype(np.float32).astype(np.float64)
    q = np.asarray(queries)[:, :3].astype(np.float32).astype(np.float64)
    out = np.empty((len(q), len(p)), dtype=np.float64)
    chunk = max(1, 2_000_000 // max(1, len(p)))
    for s in range(0, len(q), chunk):
        qc = q[s : s + chunk]
        dx = p[None, :, 0] - qc[:, None, 0]
        dy = p[None, :, 1] - qc[:, None, 1]
        dz = p[None, :, 2] - qc[:, None, 2]
        out[s : s + chunk] = dx * dx + dy * dy + dz * dz
    return out


def ref_within(points, queries, radius) -> np.ndarray:
    """(Q, N) bool: point j strictly within the radius of query i (radius: scalar or per query)."""
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(queries),))
    return ref_sq_dists(points, queries) < (r * r)[:, None]


def ref_lists(mask) -> list[np.ndarray]:
    return [np.flatnonzero(row) for row in mask]


def ref_knn(points, queries, k):
    d2 = ref_sq_dists(points, queries)
    n = d2.shape[1]
    idx = np.full((len(queries), k), -1, dtype=np.int64)
    dist = np.full((len(queries), k), np.inf)
    ids = np.arange(n)
    for i in range(len(queries)):
        order = np.lexsort((ids, d2[i]))[:k]  # nearest first, ties: lower index first
        idx[i, : len(order)] = order
        dist[i, : len(order)] = np.sqrt(d2[i, order])
    return idx, dist


# ----------------------------------------------------------------------
# PP-scores (docs/method.md §2): per-traversal counts within r (strict), entropy
# over log T.
# (from tests/test_ppscore.py)


def ref_counts_one(points, queries, radius) -> np.ndarray:
    p = np.asarray(points)[:, :3].astype(np.float32).astype(np.float64)
    q = np.asarray(queries)[:, :3].astype(np.float32).astype(np.float64)
    out = np.zeros(len(q), dtype=np.int64)
    if len(p) == 0:
        return out
    r2 = radius * radius
    chunk = max(1, 2_000_000 // len(p))
    for s in range(0, len(q), chunk):
        qc = q[s : s + chunk]
        dx = p[None, :, 0] - qc[:, None, 0]
        dy = p[None, :, 1] - qc[:, None, 1]
        dz = p[None, :, 2] - qc[:, None, 2]
        out[s : s + chunk] = ((dx * dx + dy * dy + dz * dz) < r2).sum(axis=1)
    return out


def ref_counts(queries, traversals, radius) -> np.ndarray:
    return np.stack([ref_counts_one(t, queries, radius) for t in traversals], axis=1)


def ref_entropy(counts) -> np.ndarray:
    c = np.asarray(counts, dtype=np.float64)
    T = c.shape[1]
    total = c.sum(axis=1)
    out = np.zeros(len(c))
    for i in range(len(c)):
        if total[i] == 0:
            continue
        pr = c[i][c[i] > 0] / total[i]
        out[i] = -(pr * np.log(pr)).sum() / math.log(T)
    return out


# ----------------------------------------------------------------------
# Multi-traversal aggregation (docs/method.md §1).
# (from tests/test_aggregate.py)


def ref_transform(frames, poses, reference_pose, max_range=None, ego_box=None):
    """Concatenated (M, 3) float64 reference-frame points, and per-point keep decisions."""
    to_ref = np.linalg.inv(np.asarray(reference_pose, np.float64))
    parts = []
    for f, pose in zip(frames, poses):
        p = np.asarray(f)[:, :3].astype(np.float32).astype(np.float64)
        keep = np.ones(len(p), bool)
        if ego_box is not None:
            hx, hy = np.broadcast_to(np.asarray(ego_box, np.float64), (2,))
            keep &= ~((np.abs(p[:, 0]) < hx) & (np.abs(p[:, 1]) < hy))
        hom = np.concatenate([p, np.ones((len(p), 1))], axis=1)
        w = (to_ref @ np.asarray(pose, np.float64) @ hom.T).T[:, :3]
        if max_range is not None:
            keep &= w[:, 0] ** 2 + w[:, 1] ** 2 <= max_range**2
        parts.append(w[keep])
    return np.concatenate(parts) if parts else np.empty((0, 3))


def ref_voxel(cloud, voxel):
    """First-seen-order centroids of the voxels floor((p - lo) / v), lo = min corner."""
    p = np.asarray(cloud, np.float32).astype(np.float64)
    if len(p) == 0:
        return np.empty((0, 3)), np.empty((0, 3), np.int64), np.empty(0, np.int64)
    lo = p.min(axis=0)
    keys = np.floor((p - lo) * (1.0 / voxel)).astype(np.int64)
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))  # first-seen order
    vid = rank[inverse]
    n = len(first)
    counts = np.bincount(vid, minlength=n)
    cent = np.stack([np.bincount(vid, weights=p[:, a], minlength=n) for a in range(3)], axis=1) / counts[:, None]
    return cent, uniq[np.argsort(first, kind="stable")], vid


# ----------------------------------------------------------------------
# Box geometry: shapely polygons, the point-in-box rule, greedy NMS.
# (from tests/test_boxes.py)


def rect_polygon(cx, cy, w, h, theta):
    c, s = math.cos(theta), math.sin(theta)
    pts = []
    for lx, ly in ((-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)):
        pts.append((cx + c * lx - s * ly, cy + s * lx + c * ly))
    return Polygon(pts)


def ref_rect_iou(a, b):
    if a[2] <= 0 or a[3] <= 0 or b[2] <= 0 or b[3] <= 0:
        return 0.0
    pa, pb = rect_polygon(*a), rect_polygon(*b)
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def ref_box_iou(a, b, three_d):
    ra = (a[0], a[1], a[3], a[4], a[6])
    rb = (b[0], b[1], b[3], b[4], b[6])
    if not three_d:
        return ref_rect_iou(ra, rb)
    if min(a[3], a[4], a[5], b[3], b[4], b[5]) <= 0:
        return 0.0
    inter = rect_polygon(*ra).intersection(rect_polygon(*rb)).area
    h = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    iv = inter * h
    return iv / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - iv)


def ref_matrix(fn, a, b, *args):
    return np.array([[fn(x, y, *args) for y in b] for x in a]).reshape(len(a), len(b))


def ref_points_in_boxes(points, boxes):
    pts = points.astype(np.float64)
    inside = np.zeros((len(pts), len(boxes)), dtype=bool)
    for k, (x, y, z, dx, dy, dz, h) in enumerate(boxes):
        c, s = math.cos(h), math.sin(h)
        ddx, ddy = pts[:, 0] - x, pts[:, 1] - y
        lx = ddx * c + ddy * s
        ly = -ddx * s + ddy * c
        inside[:, k] = (np.abs(pts[:, 2] - z) <= dz / 2) & (np.abs(lx) < dx / 2) & (np.abs(ly) < dy / 2)
    return inside


def ref_nms(boxes, scores, thr, three_d):
    iou = np.array([[ref_box_iou(a, b, three_d) for b in boxes] for a in boxes])
    order = sorted(range(len(boxes)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(iou[i, k] <= thr for k in keep):
            keep.append(i)
    return keep


# ----------------------------------------------------------------------
# Point-detector index ops (rote.geometry.ops) on torch tensors, float64 from float32
# coordinates.
# (from tests/test_ops.py)


def d2_matrix(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (len(a), len(b)) in float64 from float32 coordinates,
    summed in the core's order: dx*dx + dy*dy + dz*dz."""
    a = a.to(torch.float32).to(torch.float64)
    b = b.to(torch.float32).to(torch.float64)
    d = a[:, None, :] - b[None, :, :]
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]


def ref_fps(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    pts = xyz.to(torch.float32).to(torch.float64)
    mind = torch.full((len(pts),), math.inf, dtype=torch.float64)
    chosen = [0]
    for _ in range(1, npoint):
        d = pts - pts[chosen[-1]]
        mind = torch.minimum(mind, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        chosen.append(int(torch.argmax(mind)))  # first maximum: lowest index
    return torch.tensor(chosen, dtype=torch.int64)


def ref_ball_query(xyz, new_xyz, radius, nsample):
    inside = d2_matrix(new_xyz, xyz) < radius * radius
    idx = torch.zeros((len(new_xyz), nsample), dtype=torch.int64)
    found = torch.zeros(len(new_xyz), dtype=torch.bool)
    for q in range(len(new_xyz)):
        hits = torch.nonzero(inside[q]).flatten()[:nsample]
        if len(hits):
            idx[q] = hits[0]
            idx[q, : len(hits)] = hits
            found[q] = True
    return idx, found


def ref_three_nn(unknown, known):
    d2 = d2_matrix(unknown, known)
    order = torch.sort(d2, dim=1, stable=True).indices[:, :3]  # ties: lower index
    while order.shape[1] < 3:
        order = torch.cat([order, order[:, -1:]], dim=1)
    dist = torch.sqrt(torch.gather(d2, 1, order)).to(torch.float32)
    return dist, order


def ref_inside(points, box, enlarge):
    """Point-in-box rule of rote.geometry.boxes for one box grown by `enlarge` per side."""
    x, y, z, dx, dy, dz, h = (float(v) for v in box)
    p = points.astype(np.float32).astype(np.float64)
    c, s = math.cos(h), math.sin(h)
    ddx, ddy = p[:, 0] - x, p[:, 1] - y
    lx = ddx * c + ddy * s
    ly = -ddx * s + ddy * c
    hx, hy, hz = 0.5 * (dx + 2.0 * enlarge), 0.5 * (dy + 2.0 * enlarge), 0.5 * (dz + 2.0 * enlarge)
    return (np.abs(p[:, 2] - z) <= hz) & (np.abs(lx) < hx) & (np.abs(ly) < hy)


def ref_roi_pool(points, boxes, num_sampled, enlarge):
    idx = np.zeros((len(boxes), num_sampled), dtype=np.int64)
    empty = np.zeros(len(boxes), dtype=bool)
    for k, box in enumerate(boxes):
        hits = np.flatnonzero(ref_inside(points, box, enlarge))
        if len(hits) == 0:
            empty[k] = True
        else:
            idx[k] = hits[np.arange(num_sampled) % len(hits)] if len(hits) < num_sampled else hits[:num_sampled]
    return idx, empty


# ----------------------------------------------------------------------
# KITTI AP: a slow, direct reimplementation of docs/method.md §6.1
# (shapely overlaps, Python loops).
# (from tests/test_eval_kitti.py)


LEVELS = {"easy": (40, 0, 0.15), "moderate": (25, 1, 0.30), "hard": (25, 2, 0.50)}


NEIGHBOUR = {"car": "van", "pedestrian": "person_sitting"}


def to_anno(rows, with_score):
    anno = {
        "name": np.array([r["name"] for r in rows], dtype="<U16"),
        "truncated": np.array([r.get("trunc", 0.0) for r in rows], dtype=float),
        "occluded": np.array([r.get("occ", 0.0) for r in rows], dtype=float),
        "alpha": np.array([r["alpha"] for r in rows], dtype=float),
        "bbox": np.array([r["bbox"] for r in rows], dtype=float).reshape(-1, 4),
        "dimensions": np.array([r["dims"] for r in rows], dtype=float).reshape(-1, 3),
        "location": np.array([r["loc"] for r in rows], dtype=float).reshape(-1, 3),
        "rotation_y": np.array([r["ry"] for r in rows], dtype=float),
    }
    if with_score:
        anno["score"] = np.array([r["score"] for r in rows], dtype=float)
    return anno


def footprint(loc, dims, ry):
    """Camera x-z footprint: corners R_y(ry) (+-l/2, 0, +-w/2) + location."""
    l, _, w = dims
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for ox, oz in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        pts.append((loc[0] + c * ox + s * oz, loc[2] - s * ox + c * oz))
    return Polygon(pts)


def ref_overlap(metric, g, gi, d, di):
    if metric == "bbox":
        a, b = d["bbox"][di], g["bbox"][gi]
        iw = min(a[2], b[2]) - max(a[0], b[0])
        ih = min(a[3], b[3]) - max(a[1], b[1])
        if iw <= 0 or ih <= 0:
            return 0.0
        inter = iw * ih
        return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)
    gd, dd = g["dimensions"][gi], d["dimensions"][di]
    if min(gd[0], gd[2], dd[0], dd[2]) <= 0:
        return 0.0
    pg = footprint(g["location"][gi], gd, g["rotation_y"][gi])
    pd = footprint(d["location"][di], dd, d["rotation_y"][di])
    inter = pg.intersection(pd).area
    if metric == "bev":
        return inter / (pg.area + pd.area - inter) if inter > 0 else 0.0
    yg, yd = g["location"][gi][1], d["location"][di][1]
    hv = min(yg, yd) - max(yg - gd[1], yd - dd[1])
    if hv <= 0 or inter <= 0:
        return 0.0
    vg, vd = gd[0] * gd[1] * gd[2], dd[0] * dd[1] * dd[2]
    return inter * hv / (vg + vd - inter * hv)


def ref_dontcare_overlap(g, gi, d, di):
    a, b = d["bbox"][di], g["bbox"][gi]
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    return iw * ih / ((a[2] - a[0]) * (a[3] - a[1]))


class Reference:
    def __init__(self, gts, dts):
        self.gts, self.dts = gts, dts
        self.ov = {}
        for m in ("bbox", "bev", "3d"):
            self.ov[m] = [
                np.array(
                    [[ref_overlap(m, g, i, d, j) for i in range(len(g["name"]))] for j in range(len(d["name"]))]
                ).reshape(len(d["name"]), len(g["name"]))
                for g, d in zip(gts, dts)
            ]
        self.dc = [
            np.array(
                [[ref_dontcare_overlap(g, i, d, j) for i in range(len(g["name"]))] for j in range(len(d["name"]))]
            ).reshape(len(d["name"]), len(g["name"]))
            for g, d in zip(gts, dts)
        ]

    # Status rules: 0 valid, 1 ignored, -1 not considered.
    @staticmethod
    def difficulty_status(g, d, cls, level):
        min_h, max_occ, max_trunc = LEVELS[level]
        gs, ds = [], []
        for i, name in enumerate(g["name"]):
            name = name.lower()
            b = g["bbox"][i]
            too_hard = g["occluded"][i] > max_occ or g["truncated"][i] > max_trunc or (b[3] - b[1]) <= min_h
            if name == cls and not too_hard:
                gs.append(0)
            elif name == cls or name == NEIGHBOUR.get(cls):
                gs.append(1)
            else:
                gs.append(-1)
        for j, name in enumerate(d["name"]):
            b = d["bbox"][j]
            if abs(b[3] - b[1]) < min_h:
                ds.append(1)
            elif name.lower() == cls:
                ds.append(0)
            else:
                ds.append(-1)
        return gs, ds

    @staticmethod
    def range_status(g, d, cls, lo, hi, convention):
        gs, ds = [], []
        for i, name in enumerate(g["name"]):
            name, z = name.lower(), g["location"][i][2]
            if convention == "remove":
                inside = lo < z <= hi
                gs.append(0 if (name == cls and inside) else 1 if (name == NEIGHBOUR.get(cls) and inside) else -1)
            else:
                inside = lo < z < hi
                hard = g["occluded"][i] > 2 or g["truncated"][i] > 0.5
                if name == cls:
                    gs.append(0 if inside and not hard else 1)
                elif name == NEIGHBOUR.get(cls):
                    gs.append(1)
                else:
                    gs.append(-1)
        for j, name in enumerate(d["name"]):
            name, z = name.lower(), d["location"][j][2]
            if convention == "remove":
                ds.append(0 if (name == cls and lo < z <= hi) else -1)
            else:
                ds.append((0 if lo < z < hi else 1) if name == cls else -1)
        return gs, ds

    def ap(self, metric, cls, statuses, o):
        ovm = self.ov["bbox" if metric == "aos" else metric]
        # Thresholds: greedy matching with all scores.
        scores, n_valid = [], 0
        for s, (g, d) in enumerate(zip(self.gts, self.dts)):
            gs, ds = statuses[s]
            n_valid += sum(1 for x in gs if x == 0)
            taken = set()
            for i in range(len(gs)):
                if gs[i] == -1:
                    continue
                best, best_score = None, None
                for j in range(len(ds)):
                    if ds[j] == -1 or j in taken or not ovm[s][j, i] > o:
                        continue
                    if best is None or d["score"][j] > best_score:
                        best, best_score = j, d["score"][j]
                if best is not None:
                    taken.add(best)
                    if gs[i] == 0 and ds[best] == 0:
                        scores.append(best_score)
        scores.sort(reverse=True)
        thresholds, target = [], 0.0
        for i, sc in enumerate(scores):
            last = i == len(scores) - 1
            here, nxt = (i + 1) / n_valid, ((i + 2) / n_valid if not last else (i + 1) / n_valid)
            if not last and (nxt - target) < (target - here):
                continue
            thresholds.append(sc)
            target += 1 / 40.0
        prec, aos = np.zeros(41), np.zeros(41)
        for k, t in enumerate(thresholds):
            tp = fp = fn = 0
            sim = 0.0
            for s, (g, d) in enumerate(zip(self.gts, self.dts)):
                gs, ds = statuses[s]
                live = [j for j in range(len(ds)) if ds[j] != -1 and d["score"][j] >= t]
                taken = set()
                for i in range(len(gs)):
                    if gs[i] == -1:
                        continue
                    cands = [j for j in live if j not in taken and ovm[s][j, i] > o]
                    valid = [j for j in cands if ds[j] == 0]
                    if valid:
                        pick = max(valid, key=lambda j: (ovm[s][j, i], -j))
                    elif cands:
                        pick = cands[0]
                    else:
                        pick = None
                    if pick is None:
                        fn += gs[i] == 0
                    elif gs[i] == 1 or ds[pick] == 1:
                        taken.add(pick)
                    else:
                        tp += 1
                        sim += (1 + math.cos(g["alpha"][i] - d["alpha"][pick])) / 2
                        taken.add(pick)
                for j in live:
                    if ds[j] != 0 or j in taken:
                        continue
                    if metric in ("bbox", "aos") and any(
                        g["name"][i].lower() == "dontcare" and self.dc[s][j, i] > o for i in range(len(gs))
                    ):
                        continue
                    fp += 1
            prec[k] = tp / (tp + fp) if tp + fp else 0.0
            aos[k] = sim / (tp + fp) if tp + fp else 0.0
        curve = aos if metric == "aos" else prec
        env = np.array([curve[k:].max() for k in range(41)])
        return {11: 100 / 11 * env[0:41:4].sum(), 40: 100 / 40 * env[1:41].sum()}


# ----------------------------------------------------------------------
# Distance-matched AP (docs/method.md §6.3), step by step with Python loops.
# (from tests/test_eval_distance.py)


def ref_ap(gt, dt, cls, th, lo, hi):
    """docs/method.md §6.3, step by step, with Python loops."""

    def dist(b):
        return float(np.hypot(b[0], b[1]))

    gts = {
        s: [b for n, b in zip(g["name"], g["boxes_lidar"]) if n.lower() == cls and lo <= dist(b) < hi]
        for s, g in enumerate(gt)
    }
    preds = []
    for s, d in enumerate(dt):
        for n, b, sc in zip(d["name"], d["boxes_lidar"], d["score"]):
            if n.lower() == cls and lo <= dist(b) < hi:
                preds.append((sc, len(preds), s, b))
    npos = sum(len(v) for v in gts.values())
    if npos == 0 or not preds:
        return 0.0
    preds.sort(key=lambda p: (p[0], p[1]), reverse=True)  # by score, ties: later first
    taken = set()
    hits = []
    for _, _, s, b in preds:
        best, best_d = None, np.inf
        for i, g in enumerate(gts[s]):
            if (s, i) in taken:
                continue
            d = float(np.hypot(g[0] - b[0], g[1] - b[1]))
            if d < best_d:
                best, best_d = i, d
        hit = best is not None and best_d < th
        if hit:
            taken.add((s, best))
        hits.append(1.0 if hit else 0.0)
    if not any(hits):
        return 0.0
    tp = np.cumsum(hits)
    fp = np.cumsum(1 - np.array(hits))
    prec = tp / (tp + fp)
    rec = tp / npos
    grid = np.linspace(0, 1, 101)
    p = np.interp(grid, rec, prec, right=0)[11:]
    return float(np.mean(np.maximum(p - 0.1, 0.0)) / 0.9)


# ----------------------------------------------------------------------
# Voxelization (one point at a time) and the dense layouts the sparse
# convolutions are checked against.
# (from tests/test_sparse.py)


def dense_weight(layer):
    """(K, Cin, Cout) -> conv3d's (Cout, Cin, kz, ky, kx), differentiable."""
    k = layer.kernel_size
    return layer.weight.reshape(*k, layer.in_channels, layer.out_channels).permute(4, 3, 0, 1, 2)


def at_sites(dense, idx):
    idx = idx.long()
    return dense[idx[:, 0], :, idx[:, 1], idx[:, 2], idx[:, 3]]


def reference_voxelize(points, voxel_size, point_range, max_points, max_voxels):
    """Slow and obvious: one point at a time, dict of first-seen voxels."""
    lo = np.asarray(point_range[:3], np.float64)
    hi = np.asarray(point_range[3:], np.float64)
    size = np.asarray(voxel_size, np.float64)
    grid = np.round((hi - lo) / size).astype(np.int64)
    ids, coords, rows = {}, [], []
    for i, p in enumerate(points):
        v = np.floor((p[:3].astype(np.float64) - lo) / size).astype(np.int64)
        if (v < 0).any() or (v >= grid).any():
            continue
        key = (int(v[2]), int(v[1]), int(v[0]))
        if key not in ids:
            if len(ids) >= max_voxels:
                continue
            ids[key] = len(coords)
            coords.append(key)
            rows.append([])
        if len(rows[ids[key]]) < max_points:
            rows[ids[key]].append(i)
    c = points.shape[1]
    feats = np.zeros((len(coords), max_points, c), np.float32)
    for j, r in enumerate(rows):
        feats[j, : len(r)] = points[r]
    return feats, np.array(coords, np.int32).reshape(-1, 3), np.array([len(r) for r in rows], np.int32), rows
