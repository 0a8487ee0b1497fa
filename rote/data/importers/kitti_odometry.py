"""``kitti-odometry``: drives in the KITTI odometry layout (also SemanticKITTI's).

Source layout (``SRC`` holds ``sequences/``)::

    sequences/NN/velodyne/NNNNNN.bin   float32 x y z intensity, x forward
    sequences/NN/calib.txt             P0..P3 and Tr (LiDAR -> camera 0)
    sequences/NN/poses.txt             (SemanticKITTI) or poses/NN.txt (KITTI):
                                       one 3x4 pose per line, camera 0 of the
                                       scan -> world, row-major

Each sequence is one traversal, its scans in file order. A LiDAR pose is
``A . C . Tr`` with C the camera pose and A the fixed turn from camera axes
(x right, y down, z forward) to rote's (x forward, y left, z up); A is the
same for every sequence, so poses that share a world frame (GNSS/INS, a
map) still share one after the conversion. KITTI's own odometry poses start
every sequence at the identity: such sequences do not share a frame, and a
set whose sequences do not overlap is refused unless ``align="icp"``
registers each sequence to the first with Open3D's ICP (starting from the
poses as given, so the drives must start within a couple of metres of each
other). ``poses_frame="lidar"`` reads poses that already are LiDAR -> world.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rote.data.importers.base import ImportDataError, ScanRecord, check_rigid, write_layout, yaw_of
from rote.data.kitti import Calibration
from rote.utils.lockfile import holds_folder_lock

# Camera axes -> rote's LiDAR-like axes: x_l = z_c, y_l = -x_c, z_l = -y_c.
CAMERA_TO_ROTE = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)


def read_odometry_calib(path: Path) -> dict:
    if not path.is_file():
        raise ImportDataError(f"missing calibration file: {path}")
    mats = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise ImportDataError(f"{path}:{lineno}: expected 'NAME: values', got {line[:60]!r}")
        try:
            mats[key.strip()] = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise ImportDataError(f"{path}:{lineno}: non-numeric value in {key.strip()}") from None
    tr = next((mats[k] for k in ("Tr", "Tr_velo_to_cam", "Tr_velo_cam") if k in mats), None)
    if tr is None or tr.size != 12:
        raise ImportDataError(
            f"{path}: no Tr (3x4 LiDAR -> camera 0) in the calibration file (has: {', '.join(mats) or 'nothing'})"
        )
    p2 = mats.get("P2", mats.get("P0"))
    if p2 is None or p2.size != 12:
        raise ImportDataError(f"{path}: no P2 (or P0) 3x4 projection in the calibration file")
    tr4 = np.vstack([tr.reshape(3, 4), [0, 0, 0, 1]])
    check_rigid(tr4, f"{path}: Tr")
    return {"Tr": tr4, "P2": p2.reshape(3, 4)}


def read_poses_file(path: Path) -> np.ndarray:
    """(F, 4, 4) poses of a file with one row-major 3x4 matrix per line."""
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.split()])
        except ValueError:
            raise ImportDataError(f"{path}:{lineno}: non-numeric value in the pose") from None
        if v.size != 12:
            raise ImportDataError(f"{path}:{lineno}: a pose line has 12 values (3x4, row-major), got {v.size}")
        m = np.vstack([v.reshape(3, 4), [0, 0, 0, 1]])
        check_rigid(m, f"{path}:{lineno}")
        poses.append(m)
    return np.array(poses).reshape(-1, 4, 4)


def _sequences_dir(src: Path) -> Path:
    for d in (src / "sequences", src / "dataset" / "sequences"):
        if d.is_dir():
            return d
    raise ImportDataError(f"{src} is not in the KITTI odometry layout: no sequences/ folder")


def _poses_path(seqdir: Path, name: str) -> Path:
    for p in (seqdir / name / "poses.txt", seqdir.parent / "poses" / f"{name}.txt"):
        if p.is_file():
            return p
    raise ImportDataError(
        f"sequence {name}: no poses (looked for {seqdir / name / 'poses.txt'} and "
        f"{seqdir.parent / 'poses' / f'{name}.txt'})"
    )


def overlap_shares(positions: list, match_distance: float = 3.0) -> list:
    """For each traversal, the share of its scans with a scan of another
    traversal within `match_distance` (2-D)."""
    shares = []
    for t, p in enumerate(positions):
        others = [q for u, q in enumerate(positions) if u != t and len(q)]
        if not len(p) or not others:
            shares.append(0.0)
            continue
        other = np.concatenate(others)[:, :2]
        near = np.zeros(len(p), bool)
        for i in range(0, len(p), 512):  # bounded memory
            d = np.linalg.norm(p[i : i + 512, None, :2] - other[None], axis=2)
            near[i : i + 512] = d.min(axis=1) <= match_distance
        shares.append(float(near.mean()))
    return shares


def _downsampled_cloud(files, poses, voxel: float, max_scans: int = 400):
    """The scans of a sequence in its world frame, voxel-downsampled (Open3D)."""
    import open3d as o3d

    idx = np.unique(np.linspace(0, len(files) - 1, min(max_scans, len(files))).round().astype(int))
    parts = []
    for i in idx:
        pts = np.fromfile(files[i], dtype="<f4").reshape(-1, 4)[:, :3].astype(np.float64)
        pts = pts[np.linalg.norm(pts[:, :2], axis=1) < 50]
        parts.append(pts @ poses[i][:3, :3].T + poses[i][:3, 3])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(parts)))
    return pc.voxel_down_sample(voxel)


def icp_align(source_files, source_poses, target_files, target_poses, *, voxel: float = 0.3):
    """Rigid transform that moves the source sequence's world frame onto the
    target's (point-to-plane ICP from the identity, coarse to fine: voxels
    of 1, 0.4 and `voxel` m, match distances 3, 1 and 0.5 m), with the
    final fit's fitness (share of source points with a target point within
    0.5 m) and RMSE of those matches."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src0 = _downsampled_cloud(source_files, source_poses, voxel)
    dst0 = _downsampled_cloud(target_files, target_poses, voxel)
    t = np.eye(4)
    for size, dist, iters in ((1.0, 3.0, 30), (0.4, 1.0, 30), (voxel, 0.5, 40)):
        src = src0.voxel_down_sample(size) if size > voxel else src0
        dst = dst0.voxel_down_sample(size) if size > voxel else dst0
        dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * size, max_nn=16))
        res = reg.registration_icp(
            src,
            dst,
            dist,
            t,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=iters),
        )
        t = np.asarray(res.transformation)
    return t, float(res.fitness), float(res.inlier_rmse)


def _check_options(src: Path, poses_frame: str, align: str) -> None:
    if not src.is_dir():
        raise ImportDataError(f"source folder not found: {src}")
    if poses_frame not in ("camera", "lidar"):
        raise ImportDataError(
            f"poses_frame must be 'camera' (KITTI: camera 0 -> world) or 'lidar', got {poses_frame!r}"
        )
    if align not in ("none", "icp"):
        raise ImportDataError(f"align must be 'none' or 'icp', got {align!r}")


def _sequence_names(seqdir: Path, sequences) -> list:
    """The sequences to import: those named, or every one with a velodyne/ folder."""
    names = sorted(d.name for d in seqdir.iterdir() if d.is_dir() and (d / "velodyne").is_dir())
    if sequences is not None:
        want = [str(s) for s in sequences]
        missing = [s for s in want if s not in names]
        if missing:
            raise ImportDataError(
                f"sequence(s) {', '.join(missing)} not found in {seqdir} (found: {', '.join(names) or 'none'})"
            )
        names = want
    if not names:
        raise ImportDataError(f"{seqdir}: no sequence with a velodyne/ folder")
    return names


def _read_sequence(seqdir: Path, name: str, poses_frame: str) -> dict:
    """A sequence's scan files, LiDAR poses and calibration, checked."""
    files = sorted((seqdir / name / "velodyne").glob("*.bin"))
    if len(files) < 2:
        raise ImportDataError(
            f"sequence {name}: {len(files)} scan(s) in {seqdir / name / 'velodyne'}; a traversal needs at least 2"
        )
    bad_names = [f.name for i, f in enumerate(files) if not re.fullmatch(rf"0*{i}\.bin", f.name)]
    if bad_names:
        raise ImportDataError(
            f"sequence {name}: scans must be numbered 0, 1, 2, ... in "
            f"{seqdir / name / 'velodyne'} (the poses are matched by line number); "
            f"first off: {bad_names[0]}"
        )
    ppath = _poses_path(seqdir, name)
    raw = read_poses_file(ppath)
    if len(raw) != len(files):
        raise ImportDataError(f"{ppath}: {len(raw)} poses for {len(files)} scans of sequence {name}")
    cal = read_odometry_calib(seqdir / name / "calib.txt")
    if poses_frame == "camera":
        poses = CAMERA_TO_ROTE @ raw @ cal["Tr"]
    else:
        poses = raw
    return {
        "name": name,
        "files": files,
        "poses": poses,
        "calib": cal,
        "poses_file": ppath,
        "starts_at_identity": bool(np.abs(raw[0] - np.eye(4)).max() < 1e-6),
    }


def _align_by_icp(seqs: list, min_fitness: float, max_rmse: float, progress: bool, notes: list) -> dict:
    """Move every sequence after the first onto the first's world frame (ICP);
    refuses a poor fit. Returns each moved sequence's alignment record."""
    alignment = {}
    first = seqs[0]
    for s in tqdm(seqs[1:], desc="kitti-odometry: ICP", unit="seq", disable=not progress):
        t, fit, rmse = icp_align(s["files"], s["poses"], first["files"], first["poses"])
        alignment[s["name"]] = {
            "to": first["name"],
            "transform": np.round(t, 9).tolist(),
            "fitness": round(fit, 4),
            "rmse_m": round(rmse, 4),
        }
        notes.append(
            f"ICP {s['name']} -> {first['name']}: fitness {fit:.3f} (share of points with a match "
            f"within 0.5 m), RMSE {rmse:.3f} m, shift {np.linalg.norm(t[:3, 3]):.2f} m"
        )
        if fit < min_fitness or rmse > max_rmse:
            raise ImportDataError(
                f"sequence {s['name']}: ICP onto sequence {first['name']} fits poorly (fitness {fit:.3f}, "
                f"needs >= {min_fitness}; RMSE {rmse:.3f} m, needs <= {max_rmse}); the drives may not cover the "
                "same place or may start too far apart for ICP from the given poses"
            )
        s["poses"] = t @ s["poses"]
    return alignment


def _check_one_world_frame(seqs: list, align: str, match_distance: float, min_overlap: float, notes: list) -> None:
    """Refuse sequences that are not in one world frame: several that start
    at the identity (unaligned), or too little overlap between them."""
    ident = [s["name"] for s in seqs if s["starts_at_identity"]]
    if align == "none" and len(ident) > 1:
        raise ImportDataError(
            f"sequences {', '.join(ident)} each start at the identity, as KITTI odometry's own poses do: their poses "
            "are in a frame per sequence, not one world frame, so they do not overlap in one world frame. "
            "Traversals of one place need poses in one world frame (GNSS/INS or a map); --align icp registers "
            "each sequence to the first."
        )
    if len(seqs) <= 1:
        notes.append("one sequence only: PP-scores need at least 3 traversals of the same place")
        return
    shares = overlap_shares([s["poses"][:, :3, 3] for s in seqs], match_distance)
    poor = [(s["name"], sh) for s, sh in zip(seqs, shares) if sh < min_overlap]
    if poor:
        hint = ""
        if align == "none" and ident:
            hint = f" Sequence {ident[0]} starts at the identity (KITTI odometry's frame per sequence)."
        raise ImportDataError(
            "the sequences do not overlap in one world frame: "
            + ", ".join(
                f"{n} has {100 * sh:.0f}% of its scans within {match_distance:g} m of another sequence"
                for n, sh in poor
            )
            + f" (need {100 * min_overlap:.0f}%)."
            + hint
            + " Traversals of one place need poses in one world frame (GNSS/INS or a map); "
            "--align icp registers each sequence to the first."
        )


def _scan_records(seqs: list) -> list:
    """One record per scan, sequences in order, scans in file order; the
    point files are linked (they already are rote's format)."""
    records = []
    for s in seqs:
        cal = s["calib"]
        calib = Calibration(cal["P2"], np.eye(3), cal["Tr"][:3])
        for f, pose in zip(s["files"], s["poses"]):
            records.append(
                ScanRecord(
                    f"{len(records):06d}",
                    s["name"],
                    pose,
                    calib,
                    str(f),
                    link=str(f),
                    ego=(float(pose[0, 3]), float(pose[1, 3]), yaw_of(pose)),
                    info={"sequence": s["name"], "scan": f.stem},
                )
            )
    return records


@holds_folder_lock("out")
def import_kitti_odometry(
    src,
    out,
    *,
    sequences=None,
    poses_frame: str = "camera",
    align: str = "none",
    match_distance: float = 3.0,
    min_overlap: float = 0.5,
    min_fitness: float = 0.6,
    max_rmse: float = 0.3,
    copy: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    workers: int | None = None,
    backend: str | None = None,
    backend_options: dict | None = None,
):
    src = Path(src)
    _check_options(src, poses_frame, align)
    seqdir = _sequences_dir(src)
    names = _sequence_names(seqdir, sequences)
    seqs = [_read_sequence(seqdir, name, poses_frame) for name in names]
    notes = []
    alignment = _align_by_icp(seqs, min_fitness, max_rmse, progress, notes) if align == "icp" else {}
    _check_one_world_frame(seqs, align, match_distance, min_overlap, notes)
    records = _scan_records(seqs)
    options = {
        "sequences": names,
        "poses_frame": poses_frame,
        "align": align,
        "match_distance": match_distance,
        "min_overlap": min_overlap,
        "copy": bool(copy),
    }
    extras = {"frame_numbering": "kitti-odometry: sequences in order, scans in file order (frame_info maps back)"}
    if alignment:
        extras["alignment"] = alignment
    return write_layout(
        out,
        "kitti-odometry",
        src,
        options,
        records,
        traversal_order=names,
        extras=extras,
        copy=copy,
        skip_bad=skip_bad,
        progress=progress,
        workers=workers,
        notes=notes,
        backend=backend,
        backend_options=backend_options,
    )
