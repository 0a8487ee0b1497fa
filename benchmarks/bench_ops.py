"""rote.geometry.ops at PointRCNN's sizes against the pure-torch code a user would write.

Workload (fixed seed): B scan-like clouds of N = 16,384 points (ground, walls,
car-sized blobs, front view 0-70 m; dense near the sensor) and PointRCNN's
(OpenPCDet default) layer sizes:

* furthest point sampling 16384 -> 4096, 4096 -> 1024, 1024 -> 256, 256 -> 128;
* ball query at each set-abstraction level (radius 0.1 / 0.5 m, nsample 16 /
  32 at the first level, ...);
* three_nn for each feature-propagation level (16384 <- 4096, ...);
* RoI pool indices: K = 512 RoIs x 512 samples, enlarge 1 m;
* BEV NMS of 9,000 proposals clustered on 60 objects at IoU 0.8 (ops.nms
  against rote.geometry.boxes.nms: the cost of the tensor wrapper).

Baselines (torch, CPU, float32): a loop FPS over the batch with a running
minimum; ball query as masked indices from squared distances (torch.cdist)
with topk of the nsample lowest; three_nn as torch.cdist + topk; RoI pool as
all points transformed into every box frame with a (K, N) mask and topk.
Baselines run one cloud at a time where a batched (B, M, N) matrix would take
gigabytes. Each line prints both times, the ratio and the fraction of index
rows on which the two agree: torch's float32 distances round differently from
rote's doubles, so points at the radius or near-ties can differ, and one
different FPS pick changes every later pick of that row (the tests check
rote against float64 references).

    python benchmarks/bench_ops.py [--batch 2] [--threads N] [--repeat 3]
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from rote.geometry import boxes as rote_boxes
from rote.geometry import ops

# OpenPCDet's PointRCNN (pointrcnn.yaml): SA npoints, radii, nsamples; FP levels.
SA_LEVELS = [
    (16384, 4096, (0.1, 0.5), (16, 32)),
    (4096, 1024, (0.5, 1.0), (16, 32)),
    (1024, 256, (1.0, 2.0), (16, 32)),
    (256, 128, (2.0, 4.0), (16, 32)),
]


def make_scans(batch: int, n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    clouds = []
    for _ in range(batch):
        m_ground, m_wall = int(0.55 * n), int(0.2 * n)
        m_cars = n - m_ground - m_wall
        # range density ~ 1 / r: uniform in r over the front view
        r = rng.uniform(2.0, 70.0, m_ground)
        a = rng.uniform(-math.pi / 4, math.pi / 4, m_ground)
        ground = np.column_stack([r * np.cos(a), r * np.sin(a), rng.normal(-1.6, 0.03, m_ground)])
        wx = rng.uniform(0, 70, m_wall)
        wall = np.column_stack(
            [wx, rng.choice([-9.0, 9.0], m_wall) + rng.normal(0, 0.05, m_wall), rng.uniform(-1.6, 3.0, m_wall)]
        )
        centres = np.column_stack([rng.uniform(5, 60, 25), rng.uniform(-7, 7, 25), np.full(25, -0.8)])
        k = rng.integers(0, 25, m_cars)
        cars = centres[k] + rng.uniform(-1, 1, (m_cars, 3)) * [2.0, 0.9, 0.75]
        cloud = np.concatenate([ground, wall, cars])[rng.permutation(n)]
        clouds.append(cloud)
    return torch.from_numpy(np.stack(clouds).astype(np.float32))


def make_rois(scans: torch.Tensor, k: int, seed: int = 1) -> torch.Tensor:
    """K proposals per scan: jittered car-sized boxes around points of the scan."""
    gen = torch.Generator().manual_seed(seed)
    rois = []
    for cloud in scans:
        centres = cloud[torch.randint(0, len(cloud), (k,), generator=gen)].double()
        size = torch.tensor([3.9, 1.6, 1.56], dtype=torch.float64) * (
            0.8 + 0.4 * torch.rand(k, 3, generator=gen, dtype=torch.float64)
        )
        heading = (torch.rand(k, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
        rois.append(torch.cat([centres, size, heading], dim=1))
    return torch.stack(rois)


def make_proposals(num: int, objects: int, seed: int = 2) -> torch.Tensor:
    """Point-head proposals: many jittered boxes per object, as every
    foreground point proposes one."""
    gen = torch.Generator().manual_seed(seed)
    centres = torch.rand(objects, 3, generator=gen, dtype=torch.float64) * torch.tensor([60.0, 30.0, 0.0])
    centres[:, 1] -= 15.0
    k = torch.randint(0, objects, (num,), generator=gen)
    jitter = torch.randn(num, 3, generator=gen, dtype=torch.float64) * 0.3
    size = torch.tensor([3.9, 1.6, 1.56], dtype=torch.float64) * (
        0.9 + 0.2 * torch.rand(num, 3, generator=gen, dtype=torch.float64)
    )
    heading = torch.randn(num, 1, generator=gen, dtype=torch.float64) * 0.2
    return torch.cat([centres[k] + jitter, size, heading], dim=1)


# ----------------------------------------------------------- torch baselines


def torch_fps(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    b, n, _ = xyz.shape
    out = torch.zeros(b, npoint, dtype=torch.int64)
    mind = torch.full((b, n), float("inf"))
    farthest = torch.zeros(b, dtype=torch.int64)
    rows = torch.arange(b)
    for i in range(npoint):
        out[:, i] = farthest
        centroid = xyz[rows, farthest][:, None, :]
        mind = torch.minimum(mind, ((xyz - centroid) ** 2).sum(-1))
        farthest = torch.argmax(mind, dim=-1)
    return out


def torch_ball_query(xyz: torch.Tensor, new_xyz: torch.Tensor, radius: float, nsample: int):
    out = []
    for p, q in zip(xyz, new_xyz):
        n = p.shape[0]
        d2 = torch.cdist(q, p) ** 2
        cand = torch.where(d2 < radius * radius, torch.arange(n), n)
        first = torch.topk(cand, min(nsample, n), dim=-1, largest=False, sorted=True).values
        found = first[:, 0] < n
        first = torch.where(first == n, first[:, :1], first)
        first[~found] = 0
        out.append(first)
    return torch.stack(out)


def torch_three_nn(unknown: torch.Tensor, known: torch.Tensor):
    dist, idx = [], []
    for u, k in zip(unknown, known):
        d, i = torch.topk(torch.cdist(u, k), 3, dim=-1, largest=False, sorted=True)
        dist.append(d)
        idx.append(i)
    return torch.stack(dist), torch.stack(idx)


def torch_roi_pool(points: torch.Tensor, rois: torch.Tensor, num_sampled: int, enlarge: float):
    out = []
    for p, r in zip(points, rois):
        n = p.shape[0]
        r = r.float()
        c, s = torch.cos(r[:, 6:7]), torch.sin(r[:, 6:7])
        dx = p[None, :, 0] - r[:, 0:1]
        dy = p[None, :, 1] - r[:, 1:2]
        lx = dx * c + dy * s
        ly = -dx * s + dy * c
        half = r[:, 3:6] / 2 + enlarge
        inside = (
            (lx.abs() < half[:, 0:1]) & (ly.abs() < half[:, 1:2]) & ((p[None, :, 2] - r[:, 2:3]).abs() <= half[:, 2:3])
        )
        cand = torch.where(inside, torch.arange(n), n)
        first = torch.topk(cand, min(num_sampled, n), dim=-1, largest=False, sorted=True).values
        count = inside.sum(-1, keepdim=True).clamp(min=1)
        cyclic = torch.gather(first, 1, torch.arange(num_sampled)[None, :] % count)
        cyclic[inside.sum(-1) == 0] = 0
        out.append(cyclic)
    return torch.stack(out)


# ------------------------------------------------------------------- timing


def best_of(fn, repeat: int):
    best, result = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def agree(a: torch.Tensor, b: torch.Tensor) -> float:
    a = a.reshape(-1, a.shape[-1]) if a.dim() > 1 else a[:, None]
    b = b.reshape(-1, b.shape[-1]) if b.dim() > 1 else b[:, None]
    return float((a == b).all(dim=-1).double().mean())


def report(name: str, t_rote: float, t_torch: float | None, agreement: float | None, baseline: str = "torch"):
    line = f"{name:<44} rote {t_rote * 1e3:9.2f} ms"
    if t_torch is not None:
        line += f"   {baseline} {t_torch * 1e3:10.2f} ms   x{t_torch / t_rote:7.1f}"
    if agreement is not None:
        line += f"   rows agree {agreement:6.1%}"
    print(line, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="OpenMP and torch threads (default: all cores)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-torch-fps", action="store_true", help="skip the slow torch FPS loop at 16384 -> 4096")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = args.threads or os.cpu_count()
    print(f"B = {args.batch}, N = 16384, {threads} threads, torch {torch.__version__}, best of {args.repeat}")

    scans = make_scans(args.batch, 16384)
    levels = [scans]
    total_rote = total_torch = 0.0
    print("\nfurthest point sampling")
    for n, npoint, _, _ in SA_LEVELS:
        xyz = levels[-1]
        t, idx = best_of(lambda: ops.furthest_point_sample(xyz, npoint, num_threads=args.threads), args.repeat)
        t_ref = ref = None
        if not (args.skip_torch_fps and n == 16384):
            t_ref, ref = best_of(lambda: torch_fps(xyz, npoint), 1)
            total_torch += t_ref
        total_rote += t
        report(f"  {n} -> {npoint}", t, t_ref, None if ref is None else agree(idx, ref))
        levels.append(torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3)))

    print("\nball query (first nsample in index order within the radius)")
    for level, (n, npoint, radii, nsamples) in enumerate(SA_LEVELS):
        xyz, centres = levels[level], levels[level + 1]
        for radius, nsample in zip(radii, nsamples):
            t, (idx, found) = best_of(
                lambda: ops.ball_query(xyz, centres, radius, nsample, num_threads=args.threads), args.repeat
            )
            t_ref, ref = best_of(lambda: torch_ball_query(xyz, centres, radius, nsample), args.repeat)
            total_rote += t
            total_torch += t_ref
            report(f"  N {n}, M {npoint}, r {radius}, nsample {nsample}", t, t_ref, agree(idx, ref))

    print("\nthree nearest neighbours (feature propagation)")
    for level in range(len(SA_LEVELS), 0, -1):
        unknown, known = levels[level - 1], levels[level]
        t, (dist, idx) = best_of(lambda: ops.three_nn(unknown, known, num_threads=args.threads), args.repeat)
        t_ref, (_, ref) = best_of(lambda: torch_three_nn(unknown, known), args.repeat)
        total_rote += t
        total_torch += t_ref
        report(f"  {unknown.shape[1]} <- {known.shape[1]}", t, t_ref, agree(idx, ref))

    print("\nRoI pool indices (512 RoIs x 512 samples, enlarge 1 m)")
    rois = make_rois(scans, 512)
    t, (idx, empty) = best_of(
        lambda: ops.roi_pool_indices(scans, rois, 512, enlarge=1.0, num_threads=args.threads), args.repeat
    )
    t_ref, ref = best_of(lambda: torch_roi_pool(scans, rois, 512, 1.0), args.repeat)
    total_rote += t
    total_torch += t_ref
    report("  first 512, cyclic", t, t_ref, agree(idx, ref))
    t_seed, _ = best_of(
        lambda: ops.roi_pool_indices(scans, rois, 512, enlarge=1.0, seed=0, num_threads=args.threads), args.repeat
    )
    report("  random subsets (seed)", t_seed, None, None)
    cyclic = (idx[..., 1:] <= idx[..., :-1]).any(-1) & ~empty
    print(
        f"  {int(cyclic.sum())} of {cyclic.numel()} RoIs hold fewer than 512 points (repeated), "
        f"{int(empty.sum())} empty"
    )

    print("\nBEV NMS, 9000 proposals (clustered on 60 objects), IoU 0.8")
    props = make_proposals(9000, 60)
    scores = torch.rand(9000, generator=torch.Generator().manual_seed(3))
    t, kept = best_of(lambda: ops.nms(props, scores, 0.8, num_threads=args.threads), args.repeat)
    t_ref, ref = best_of(
        lambda: rote_boxes.nms(props.numpy(), scores.double().numpy(), 0.8, num_threads=args.threads), args.repeat
    )
    report(
        f"  ops.nms ({len(kept)} kept)", t, t_ref, float(np.array_equal(kept.numpy(), ref)), "rote.geometry.boxes.nms"
    )
    # PointRCNN keeps the first nms_post: stopping there against sorting out every box.
    t_k, kept_k = best_of(lambda: ops.nms(props, scores, 0.8, max_keep=512, num_threads=args.threads), args.repeat)
    report(
        "  ops.nms, max_keep=512",
        t_k,
        t,
        float(np.array_equal(kept_k.numpy(), kept[:512].numpy())),
        "all, then the first 512",
    )

    print(
        f"\nFPS + ball query + three_nn + RoI pool, one forward pass of B = {args.batch}: "
        f"rote {total_rote * 1e3:.1f} ms,"
        f" torch {total_torch * 1e3:.1f} ms" + (" (torch FPS 16384 -> 4096 skipped)" if args.skip_torch_fps else "")
    )


if __name__ == "__main__":
    main()
