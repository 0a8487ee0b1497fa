"""Voxelization and sparse convolution (rote.geometry.sparse) against dense torch conv3d.

Workload (fixed seed): one scan-like cloud (ground with density falling with
range, walls, car-sized blobs; front view 0-70 m, |y| < 40 m) voxelized with
OpenPCDet's KITTI settings: voxel (0.05, 0.05, 0.1) m, range
(0, -40, -3, 70.4, 40, 1) -> grid (z, y, x) = (40, 1600, 1408) (the sparse
backbone pads z to 41), 5 points per voxel, max_voxels 16k and 40k (training
and test settings).

1. voxelize + mean VFE time.
2. On the full 41 x 1600 x 1408 grid: rule-book build of a 3^3 submanifold
   conv and of a 3^3 stride-2 padding-1 conv, and forward / forward+backward
   of SubMConv3d(16, 16) and SparseConv3d(16, 32, 3, 2, 1) (float32).
3. Sparse against dense on the same occupancy: a dense conv3d over the full
   grid needs 92 M cells x 16 channels x 4 bytes = 5.9 GB per activation and
   about 1 TFLOP per layer, beyond this benchmark's CPU budget, so both run on
   a crop of the grid with the 40k-voxel scan's voxels inside it (default
   41 x 256 x 256 voxels: x in 0-12.8 m, |y| < 6.4 m, the sensor's near
   field, where the scan is densest): SubMConv3d against conv3d(padding 1)
   and SparseConv3d(stride 2) against conv3d(stride 2, padding 1), forward
   and forward+backward. The sparse times include building the rule book;
   dense times are one run (after a warm-up). Ratios are dense / sparse.

Times are the best of --repeat runs; on a shared machine they vary a lot.

    python benchmarks/bench_sparse_conv.py [--crop 41 256 256] [--channels 16] [--repeat 3] [--device cpu]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from rote.geometry import sparse

VOXEL = (0.05, 0.05, 0.1)
RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)


def scan_cloud(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) x, y, z, intensity: 60% ground, 25% walls, 15% car-sized blobs."""
    n_ground, n_wall = int(0.6 * n), int(0.25 * n)
    n_blob = n - n_ground - n_wall
    r = 2.0 + 68.0 * rng.random(n_ground) ** 2  # dense near the sensor
    phi = rng.uniform(-0.8, 0.8, n_ground)
    ground = np.stack([r * np.cos(phi), r * np.sin(phi), -1.7 + 0.03 * rng.standard_normal(n_ground)], 1)
    wall_x = rng.uniform(0, 70, n_wall)
    wall_y = np.where(rng.random(n_wall) < 0.5, -12.0, 14.0) + 0.05 * rng.standard_normal(n_wall)
    walls = np.stack([wall_x, wall_y, rng.uniform(-1.7, 1.0, n_wall)], 1)
    centres = np.stack([rng.uniform(5, 60, 30), rng.uniform(-10, 12, 30), np.full(30, -0.9)], 1)
    which = rng.integers(0, 30, n_blob)
    blobs = centres[which] + rng.uniform(-1, 1, (n_blob, 3)) * np.array([2.0, 0.9, 0.8])
    xyz = np.concatenate([ground, walls, blobs]).astype(np.float32)
    xyz = xyz[rng.permutation(n)]
    return np.concatenate([xyz, rng.random((n, 1), dtype=np.float32)], 1)


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def shape_full_y(voxels) -> int:
    return sparse.voxel_grid_shape(VOXEL, RANGE)[1]


def sparse_input(voxels, device, channels, shape, crop=None):
    coords = voxels.coords.to(torch.int64)
    if crop is not None:  # the box z in [0, Z), x in [0, X), y centred on the sensor's axis
        lo = torch.tensor([0, (shape_full_y(voxels) - crop[1]) // 2, 0])
        coords = coords - lo
        coords = coords[((coords >= 0) & (coords < torch.tensor(crop))).all(1)]
    idx = torch.cat([torch.zeros((coords.shape[0], 1), dtype=torch.int64), coords], 1)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn((idx.shape[0], channels), generator=g).to(device).requires_grad_(True)
    return sparse.SparseTensor(feats, idx.to(torch.int32), shape, 1), feats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=120_000)
    ap.add_argument("--crop", type=int, nargs=3, default=[41, 256, 256], metavar=("Z", "Y", "X"))
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    c = args.channels
    cloud = scan_cloud(np.random.default_rng(0), args.points)
    nz, ny, nx = sparse.voxel_grid_shape(VOXEL, RANGE)
    full = (nz + 1, ny, nx)  # OpenPCDet's sparse_shape: grid z + 1
    print(f"device {device}, torch threads {torch.get_num_threads()}, {args.points} points, channels {c}")

    for max_voxels in (16_000, 40_000):
        t_vox = timed(
            lambda: sparse.mean_voxel_features(
                *sparse.voxelize(cloud, VOXEL, RANGE, max_points_per_voxel=5, max_voxels=max_voxels)[::2]
            ),
            args.repeat,
        )
        v = sparse.voxelize(cloud, VOXEL, RANGE, max_points_per_voxel=5, max_voxels=max_voxels)
        m = v.coords.shape[0]
        print(f"\n== full grid {full}, {m} voxels ({m / np.prod(full):.2e} occupancy)")
        print(f"voxelize + mean VFE           {1e3 * t_vox:9.2f} ms")
        x, _ = sparse_input(v, device, c, full)
        t = timed(lambda: sparse._subm_rules(x, (3, 3, 3)), args.repeat)
        r = sparse._subm_rules(x, (3, 3, 3))
        print(f"subm 3^3 rule book            {1e3 * t:9.2f} ms   {r.in_rows.numel()} pairs")
        t = timed(lambda: sparse._strided_rules(x, (3, 3, 3), (2, 2, 2), (1, 1, 1)), args.repeat)
        r = sparse._strided_rules(x, (3, 3, 3), (2, 2, 2), (1, 1, 1))
        print(f"stride-2 3^3 rule book        {1e3 * t:9.2f} ms   {r.out_indices.shape[0]} outputs, "
              f"{r.in_rows.numel()} pairs")  # fmt: skip
        # With an indice_key the rule book is built once (first call) and reused.
        subm = sparse.SubMConv3d(c, c, 3, indice_key="subm").to(device)
        down = sparse.SparseConv3d(c, 2 * c, 3, 2, 1, indice_key="down").to(device)
        for name, conv in (("SubMConv3d", subm), ("SparseConv3d s2", down)):

            def fwd(conv=conv):
                with torch.no_grad():
                    conv(x)
                sync(device)

            def fwd_bwd(conv=conv):
                conv(x).features.square().sum().backward()
                sync(device)

            print(f"{name:16s} forward (cached rules) {1e3 * timed(fwd, args.repeat):9.2f} ms   "
                  f"forward+backward {1e3 * timed(fwd_bwd, args.repeat):9.2f} ms")  # fmt: skip

    # Sparse against dense on a crop of the 40k-voxel scan.
    crop = tuple(args.crop)
    x, feats = sparse_input(v, device, c, crop, crop=crop)
    m = x.indices.shape[0]
    print(f"\n== crop {crop}: {m} voxels ({m / np.prod(crop):.2e} occupancy); dense vs sparse, float32")
    dense_in = x.to_dense().detach().requires_grad_(True)
    subm = sparse.SubMConv3d(c, c, 3).to(device)
    down = sparse.SparseConv3d(c, 2 * c, 3, 2, 1).to(device)
    w_subm = subm.weight.detach().reshape(3, 3, 3, c, c).permute(4, 3, 0, 1, 2).contiguous()
    w_down = down.weight.detach().reshape(3, 3, 3, c, 2 * c).permute(4, 3, 0, 1, 2).contiguous()
    cases = (
        ("SubMConv3d vs conv3d", subm, lambda: F.conv3d(dense_in, w_subm, padding=1)),
        ("SparseConv3d s2 vs conv3d s2", down, lambda: F.conv3d(dense_in, w_down, stride=2, padding=1)),
    )
    for name, conv, dense_fn in cases:

        def sp_fwd(conv=conv):
            with torch.no_grad():
                conv(sparse.SparseTensor(x.features, x.indices, crop, 1))  # fresh cache: rules included
            sync(device)

        def sp_fb(conv=conv):
            conv(sparse.SparseTensor(x.features, x.indices, crop, 1)).features.square().sum().backward()
            sync(device)

        def de_fwd(dense_fn=dense_fn):
            with torch.no_grad():
                dense_fn()
            sync(device)

        def de_fb(dense_fn=dense_fn):
            dense_fn().square().sum().backward()
            sync(device)

        ts, tsb = timed(sp_fwd, args.repeat), timed(sp_fb, args.repeat)
        td, tdb = timed(de_fwd, 1), timed(de_fb, 1)
        print(f"{name:30s} forward: sparse {1e3 * ts:8.2f} ms, dense {1e3 * td:9.2f} ms, ratio {td / ts:7.1f}x | "
              f"fwd+bwd: sparse {1e3 * tsb:8.2f} ms, dense {1e3 * tdb:9.2f} ms, ratio {tdb / tsb:7.1f}x")  # fmt: skip


if __name__ == "__main__":
    main()
