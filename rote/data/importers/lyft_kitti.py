"""``lyft-kitti``: Lyft Level 5 as the MODEST / Rote-DA converter writes it.

Source layout (``SRC`` is the converter's store folder or its
``training/`` folder)::

    training/velodyne/NNNNNN.bin  float32 x y z intensity, x forward (the raw
                                  Lyft scan rotated by 180 degrees about z)
    training/oxts/NNNNNN.txt      one line: tx ty tz roll pitch yaw, the ego
                                  pose (ego -> world; extrinsic x-y-z angles)
    training/l2e/NNNNNN.npy       float32 4x4: Lyft LiDAR -> ego
    training/calib/NNNNNN.txt     KITTI calibration, with Tr_imu_to_velo
                                  (ego -> rote's LiDAR frame)
    training/label_2/NNNNNN.txt   KITTI labels (the converter names every box
                                  "Dynamic")

plus a track list (``--track-list``): a pickle or JSON list of lists of
frame numbers, one list per Lyft scene (= traversal) in driving order.

The pose of a scan (rote's LiDAR frame -> world) is ``E . L . K`` with E
the oxts pose, L the l2e matrix and K the 180-degree turn about z (90
degrees for MODEST's nuScenes variant, ``kitti2nu=True``); it is checked
against ``E . inv(Tr_imu_to_velo)`` from the calibration, and a mismatch
is an error naming the frame. Frame ids are kept.

Optional: the authors' idx-info pickle (which neighbour scans their code
aggregates for each scan) is stored as ``neighbours.json`` for ``rote
ppscore --mode authors --neighbours``; their PP-score files
(``NNNNNN.npy``) are stored as ``ppscore_authors/``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rote.data.importers.base import (
    LYFT_CLASSES,
    BadScanError,
    ClassMap,
    ImportDataError,
    ScanRecord,
    check_rigid,
    euler_xyz_to_matrix,
    left_out_as_too_short,
    rigid,
    rz,
    write_layout,
    write_neighbours,
    yaw_of,
)
from rote.data.kitti import read_calib, read_labels
from rote.utils.lockfile import holds_folder_lock

# Native Lyft LiDAR coordinates = K . rote (KITTI) LiDAR coordinates.
K_LYFT = rz(np.pi)
K_NUSCENES = rz(np.pi / 2)
POSE_TOL_ROT = 1e-4
POSE_TOL_M = 1e-3


def load_outside_pickle(path):
    """A pickle from outside rote, through rote's restricted unpickler
    (containers, scalars and numpy arrays only)."""
    try:
        from rote.utils.safe_pickle import load_pickle
    except ImportError:  # pragma: no cover - the module ships with rote
        raise ImportDataError(
            f"{path}: reading pickles needs rote.utils.safe_pickle, which this installation lacks; "
            "give the track list as JSON instead"
        ) from None
    try:
        return load_pickle(path)
    except FileNotFoundError:
        raise ImportDataError(f"track list / idx-info file not found: {path}") from None
    except ImportDataError:
        raise
    except Exception as exc:  # refused globals, a truncated file, ...
        msg = str(exc)
        raise ImportDataError(msg if str(path) in msg else f"{path}: {msg}") from None


def _load_list_file(path):
    path = Path(path)
    if not path.is_file():
        raise ImportDataError(f"file not found: {path}")
    if path.suffix.lower() == ".json":
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ImportDataError(f"{path}: not valid JSON ({exc})") from None
    return load_outside_pickle(path)


def _as_int(v, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 0:
        raise ImportDataError(f"{where}: expected a non-negative integer frame number, got {v!r}")
    return int(v)


def read_track_list(path) -> list:
    """list[list[int]]: the traversals' frame numbers in driving order."""
    raw = _load_list_file(path)
    if not isinstance(raw, (list, tuple)) or not all(isinstance(t, (list, tuple, np.ndarray)) for t in raw):
        raise ImportDataError(
            f"{path}: a track list is a list of lists of frame numbers, one list per traversal; "
            f"got {type(raw).__name__}"
        )
    tracks = [[_as_int(v, f"{path}: track {i}") for v in t] for i, t in enumerate(raw)]
    seen = {}
    for i, t in enumerate(tracks):
        for v in t:
            if v in seen:
                raise ImportDataError(f"{path}: frame {v:06d} is in tracks {seen[v]} and {i}")
            seen[v] = i
    return tracks


def read_idx_info(path, tracks: list) -> dict:
    """The authors' idx-info: frame -> (origin track, origin position,
    [(track, [positions in that track])]), as frame ids: {fid: [[track
    name, [fid, ...]], ...]}."""
    raw = _load_list_file(path)
    if not isinstance(raw, dict):
        raise ImportDataError(
            f"{path}: idx-info is a dict frame -> (track, position, [(track, indices), ...]); got {type(raw).__name__}"
        )
    out = {}
    for key, val in raw.items():
        fid = f"{_as_int(key, f'{path}: key'):06d}"
        try:
            origin_seq, origin_pos, valid = val
            origin_seq, origin_pos = (
                _as_int(origin_seq, f"{path}: frame {fid}"),
                _as_int(origin_pos, f"{path}: frame {fid}"),
            )
            if (
                origin_seq >= len(tracks)
                or origin_pos >= len(tracks[origin_seq])
                or tracks[origin_seq][origin_pos] != int(fid)
            ):
                raise ImportDataError(
                    f"{path}: frame {fid} is not at position {origin_pos} of track {origin_seq} of "
                    "the track list: give the (train) track list that the idx-info was made from"
                )
            entries = []
            for seq, idx in valid:
                seq = _as_int(seq, f"{path}: frame {fid}")
                if seq >= len(tracks):
                    raise ImportDataError(
                        f"{path}: frame {fid} names track {seq}, the track list has {len(tracks)} "
                        "(give the train track list that the idx-info was made from)"
                    )
                idx = [_as_int(i, f"{path}: frame {fid}") for i in np.asarray(idx).reshape(-1).tolist()]
                if idx and max(idx) >= len(tracks[seq]):
                    raise ImportDataError(
                        f"{path}: frame {fid}: position {max(idx)} is past the end of track {seq} "
                        f"({len(tracks[seq])} frames)"
                    )
                entries.append([str(seq), [f"{tracks[seq][i]:06d}" for i in idx]])
        except (TypeError, ValueError) as exc:
            if isinstance(exc, ImportDataError):
                raise
            raise ImportDataError(
                f"{path}: frame {fid}: expected (track, position, [(track, indices), ...]) ({exc})"
            ) from None
        out[fid] = entries
    return out


def read_oxts(path: Path) -> np.ndarray:
    if not path.is_file():
        raise BadScanError(f"missing oxts file: {path}")
    text = path.read_text().split()
    if len(text) != 6:
        raise BadScanError(
            f"{path}: an oxts line of the Lyft conversion has 6 values (tx ty tz roll pitch yaw), got {len(text)}"
        )
    try:
        v = np.array([float(x) for x in text])
    except ValueError:
        raise BadScanError(f"{path}: non-numeric value in the oxts line") from None
    if not np.isfinite(v).all():
        raise BadScanError(f"{path}: non-finite value in the oxts line")
    return v


def read_l2e(path: Path) -> np.ndarray:
    if not path.is_file():
        raise BadScanError(f"missing l2e file: {path}")
    try:
        m = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise BadScanError(f"{path}: not a plain .npy matrix ({exc})") from None
    try:
        return check_rigid(np.asarray(m, dtype=np.float64), f"{path} (LiDAR -> ego)")
    except ImportDataError as exc:
        raise BadScanError(str(exc)) from None


def ego_pose(oxts: np.ndarray) -> np.ndarray:
    """Ego -> world from an oxts line of the conversion."""
    return rigid(euler_xyz_to_matrix(*oxts[3:6]), oxts[:3])


def lyft_kitti_pose(oxts, l2e, kitti2nu: bool = False) -> np.ndarray:
    """rote's LiDAR frame -> world: E . L . K."""
    return ego_pose(np.asarray(oxts, float)) @ np.asarray(l2e, float) @ (K_NUSCENES if kitti2nu else K_LYFT)


def _pose_gap(a, b) -> tuple:
    return float(np.abs(a[:3, :3] - b[:3, :3]).max()), float(np.abs(a[:3, 3] - b[:3, 3]).max())


def _training_dir(src: Path) -> Path:
    for d in (src / "training", src):
        if (d / "velodyne").is_dir() and (d / "oxts").is_dir():
            return d
    raise ImportDataError(
        f"{src} is not a Lyft-KITTI conversion: no training/velodyne and training/oxts (nor velodyne/ and oxts/)"
    )


def _read_scan(train: Path, fid: str, seq: int, k: np.ndarray, other_k: np.ndarray, kitti2nu: bool) -> tuple:
    """(oxts, calibration, ego pose E, LiDAR pose E . L . K, cross-checked)
    of one frame; a BadScanError for a missing or defective file."""
    vel = train / "velodyne" / f"{fid}.bin"
    if not vel.is_file():
        raise BadScanError(f"missing point file: {vel} (frame {fid} of track {seq})")
    oxts = read_oxts(train / "oxts" / f"{fid}.txt")
    l2e = read_l2e(train / "l2e" / f"{fid}.npy")
    calib_path = train / "calib" / f"{fid}.txt"
    if not calib_path.is_file():
        raise BadScanError(f"missing calibration file: {calib_path}")
    try:
        calib = read_calib(calib_path)
    except ValueError as exc:
        raise BadScanError(str(exc)) from None
    e = ego_pose(oxts)
    pose = e @ l2e @ k
    imu = calib.extra.get("Tr_imu_to_velo")
    if imu is None or imu.size != 12:
        return oxts, calib, e, pose, False
    _cross_check_pose(fid, pose, e, l2e, imu, calib_path, other_k, kitti2nu)
    return oxts, calib, e, pose, True


def _cross_check_pose(fid, pose, e, l2e, imu, calib_path, other_k, kitti2nu: bool) -> None:
    """The pose E . L . K must match E . inv(Tr_imu_to_velo) of the
    calibration; a mismatch says whether the other turn (--kitti2nu) fits."""
    m = np.vstack([imu.reshape(3, 4), [0, 0, 0, 1]])
    check = e @ np.linalg.inv(m)
    dr, dt = _pose_gap(pose, check)
    if dr > POSE_TOL_ROT or dt > POSE_TOL_M:
        hint = ""
        if max(np.array(_pose_gap(e @ l2e @ other_k, check)) / [POSE_TOL_ROT, POSE_TOL_M]) <= 1:
            hint = (
                " -- it matches without --kitti2nu (Lyft's 180-degree turn)"
                if kitti2nu
                else " -- it matches with --kitti2nu (MODEST's nuScenes variant, a 90-degree turn)"
            )
        raise ImportDataError(
            f"frame {fid}: the pose from oxts and l2e (E . L . K) disagrees with the one from "
            f"{calib_path} (E . inv(Tr_imu_to_velo)) by {dr:.2g} in rotation and {dt:.2g} m{hint}"
        )


def _read_tracks(train, tracks, track_list, kitti2nu, label_dir, cmap, skip_bad, progress) -> tuple:
    """The scan records of the tracks, one traversal per track; returns
    (records, traversal order, left out as (id, reason), scans whose pose was
    cross-checked)."""
    k = K_NUSCENES if kitti2nu else K_LYFT
    other_k = K_LYFT if kitti2nu else K_NUSCENES
    records, bad, order = [], [], []
    n_checked = 0
    for seq, track in enumerate(tqdm(tracks, desc="lyft-kitti: read poses", unit="trav", disable=not progress)):
        name = str(seq)
        if left_out_as_too_short(f"{track_list}: track {seq}", len(track), name, skip_bad, bad):
            continue
        order.append(name)
        for num in track:
            fid = f"{num:06d}"
            try:
                oxts, calib, e, pose, checked = _read_scan(train, fid, seq, k, other_k, kitti2nu)
            except BadScanError as exc:
                if not skip_bad:
                    raise ImportDataError(f"{exc} (--skip-bad leaves such scans out)") from None
                bad.append((fid, str(exc)))
                continue
            n_checked += int(checked)
            vel = train / "velodyne" / f"{fid}.bin"
            lab = label_dir / f"{fid}.txt"
            records.append(
                ScanRecord(
                    fid,
                    name,
                    pose,
                    calib,
                    str(vel),
                    link=str(vel),
                    labels=(lambda p=lab: cmap.apply(read_labels(p)) if p.is_file() else None),
                    ego=(float(oxts[0]), float(oxts[1]), yaw_of(e)),
                )
            )
    return records, order, bad, n_checked


def _drop_short_traversals(records: list, bad: list) -> list:
    """A traversal that lost scans to --skip-bad may be too short now: leave
    it out (recorded in `bad`)."""
    counts = {}
    for r in records:
        counts[r.traversal] = counts.get(r.traversal, 0) + 1
    short = [t for t, c in counts.items() if c < 2]
    if short:
        records = [r for r in records if r.traversal not in short]
        bad += [(t, "fewer than 2 scans left after skipping bad ones") for t in short]
    return records


def _known_neighbours(idx_info, tracks: list, records: list) -> dict:
    """The idx-info's neighbour lists of the imported frames, without entries
    that name a frame left out."""
    neigh = read_idx_info(idx_info, tracks)
    known = {r.frame_id for r in records}
    return {f: [e for e in v if all(x in known for x in e[1])] for f, v in neigh.items() if f in known}


def _open_source(src: Path, track_list, class_map, labels: str, ppscores) -> tuple:
    """The inputs of an import, checked: (training folder, tracks, class map,
    label folder, PP-score folder or None)."""
    if not src.is_dir():
        raise ImportDataError(f"source folder not found: {src}")
    if track_list is None:
        raise ImportDataError(
            "lyft-kitti needs the track list (--track-list FILE: the authors' "
            "lyft_2019_train_sample_tracks.pkl or a JSON list of lists of frame numbers)"
        )
    train = _training_dir(src)
    tracks = read_track_list(track_list)
    cmap = ClassMap.load(class_map, LYFT_CLASSES)
    label_dir = train / labels
    if labels != "label_2" and not label_dir.is_dir():
        raise ImportDataError(f"label folder not found: {label_dir}")
    pp_dir = Path(ppscores) if ppscores is not None else None
    if pp_dir is not None and not pp_dir.is_dir():
        raise ImportDataError(f"PP-score folder not found: {pp_dir}")
    return train, tracks, cmap, label_dir, pp_dir


def _ppscore_finder(pp_dir: Path):
    """The outside PP-score file of a frame (``NNNNNN.npy``), if any."""

    def pp_file(r: ScanRecord):
        path = pp_dir / f"{r.frame_id}.npy"
        return path if path.is_file() else None

    return pp_file


@holds_folder_lock("out")
def import_lyft_kitti(
    src,
    out,
    *,
    track_list,
    idx_info=None,
    kitti2nu: bool = False,
    class_map=None,
    labels: str = "label_2",
    ppscores=None,
    copy: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    workers: int | None = None,
    backend: str | None = None,
    backend_options: dict | None = None,
):
    src = Path(src)
    train, tracks, cmap, label_dir, pp_dir = _open_source(src, track_list, class_map, labels, ppscores)
    records, order, bad, n_checked = _read_tracks(
        train, tracks, track_list, kitti2nu, label_dir, cmap, skip_bad, progress
    )
    records = _drop_short_traversals(records, bad)
    notes = []
    if n_checked < len(records):
        notes.append(f"{len(records) - n_checked} pose(s) not cross-checked (no Tr_imu_to_velo in the calibration)")
    extras = {
        "frame_numbering": "lyft-kitti (the conversion's frame ids, kept)",
        "lyft_kitti": {"kitti2nu": bool(kitti2nu), "track_list": str(track_list)},
    }
    neigh = None if idx_info is None else _known_neighbours(idx_info, tracks, records)
    options = {
        "track_list": str(track_list),
        "idx_info": None if idx_info is None else str(idx_info),
        "kitti2nu": bool(kitti2nu),
        "class_map": class_map if isinstance(class_map, (dict, type(None))) else str(class_map),
        "labels": labels,
        "ppscores": None if pp_dir is None else str(pp_dir),
        "copy": bool(copy),
    }
    res = write_layout(
        out,
        "lyft-kitti",
        src,
        options,
        records,
        traversal_order=order,
        extras=extras,
        copy=copy,
        skip_bad=skip_bad,
        progress=progress,
        workers=workers,
        backend=backend,
        backend_options=backend_options,
        ppscores=None if pp_dir is None else _ppscore_finder(pp_dir),
        notes=notes,
        skipped=bad,
    )
    if neigh is not None:
        write_neighbours(res.root / "neighbours.json", neigh, source=str(idx_info), rule="authors-lyft")
        res.notes.append(
            f"idx-info: the authors' neighbour scans of {len(neigh)} frames -> {res.root / 'neighbours.json'}"
        )
    return res
