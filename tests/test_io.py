"""rote.data.detections: OpenPCDet result.pkl and .npz round trips, checks, unknown keys."""

import pickle

import numpy as np
import pytest

from rote.data.detections import check_detections, frame_key, load_detections, save_detections, select_boxes


def _scan(fid, n, rng, extra=True):
    d = {
        "frame_id": fid,
        "name": np.array(["Car", "Pedestrian", "Cyclist"])[rng.integers(0, 3, n)],
        "score": rng.random(n).astype(np.float32),
        "boxes_lidar": np.column_stack(
            [rng.normal(0, 20, (n, 3)), rng.uniform(0.5, 5, (n, 3)), rng.uniform(-3, 3, n)]
        ).astype(np.float32),
        "truncated": np.zeros(n),
        "occluded": np.zeros(n),
        "alpha": rng.uniform(-3, 3, n),
        "bbox": rng.uniform(0, 500, (n, 4)),
        "dimensions": rng.uniform(1, 4, (n, 3)),
        "location": rng.normal(0, 10, (n, 3)),
        "rotation_y": rng.uniform(-3, 3, n),
    }
    if extra:
        d["pred_labels"] = rng.integers(1, 4, n)
        d["cls_pred"] = rng.normal(size=(n, 3)).astype(np.float32)
    return d


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        va, vb = a[k], b[k]
        if isinstance(va, np.ndarray):
            assert np.array_equal(np.asarray(va), np.asarray(vb)), k
            assert np.asarray(va).shape == np.asarray(vb).shape, k
        else:
            assert va == vb, k


@pytest.mark.parametrize("ext", ["pkl", "npz"])
def test_round_trip(tmp_path, ext):
    rng = np.random.default_rng(0)
    dets = [_scan(f"{i:06d}", n, rng) for i, n in enumerate([5, 0, 12, 1])]
    path = save_detections(dets, tmp_path / f"det.{ext}")
    back = load_detections(path)
    assert len(back) == len(dets)
    for a, b in zip(dets, back):
        _same(a, b)


def test_pickle_unknown_keys_untouched(tmp_path):
    rng = np.random.default_rng(1)
    d = _scan("000007", 3, rng)
    meta = {"token": "abc", "nested": [1, 2]}
    d["metadata"] = meta
    d["anything"] = "kept"
    path = tmp_path / "result.pkl"
    with open(path, "wb") as f:
        pickle.dump([d], f)
    back = load_detections(path)[0]
    assert back["metadata"] == meta and back["anything"] == "kept"
    # Plain OpenPCDet readers can load what we write.
    save_detections([back], tmp_path / "out.pkl")
    with open(tmp_path / "out.pkl", "rb") as f:
        raw = pickle.load(f)
    assert type(raw) is list and type(raw[0]) is dict and raw[0]["metadata"] == meta


def test_npz_refuses_python_objects(tmp_path):
    d = _scan("000001", 2, np.random.default_rng(2))
    d["metadata"] = {"a": 1}
    with pytest.raises(ValueError, match="metadata.*pkl"):
        save_detections([d], tmp_path / "x.npz")


def test_integer_frame_ids_and_empty_scan(tmp_path):
    dets = [{"frame_id": 12, "name": np.zeros(0, "<U10"), "score": np.zeros(0), "boxes_lidar": np.zeros((0, 7))}]
    back = load_detections(save_detections(dets, tmp_path / "d.npz"))
    assert back[0]["frame_id"] == 12 and frame_key(back[0]["frame_id"]) == "000012"
    assert back[0]["boxes_lidar"].shape == (0, 7)


@pytest.mark.parametrize(
    "change, msg",
    [
        (lambda d: d.pop("score"), "missing field 'score'"),
        (lambda d: d.update(score=d["score"][:-1]), "'score' must have shape"),
        (lambda d: d.update(boxes_lidar=d["boxes_lidar"][:, :6]), "'boxes_lidar' must have shape"),
        (lambda d: d["boxes_lidar"].__setitem__((0, 0), np.nan), "non-finite"),
        (lambda d: d["boxes_lidar"].__setitem__((1, 4), -1.0), "negative size"),
        (lambda d: d.update(name=np.arange(len(d["name"]))), "str class names"),
        (lambda d: d.update(name=np.array(["Car", "", "Car", "Car"])), "empty class name"),
        (lambda d: d.update(location=d["location"][:, :2]), "'location' must have shape"),
        (lambda d: d.update(frame_id=None), "frame_id"),
    ],
)
def test_bad_fields(change, msg):
    d = _scan("000001", 4, np.random.default_rng(3))
    change(d)
    with pytest.raises(ValueError, match=msg):
        check_detections([d])


def test_duplicate_frames_and_bad_files(tmp_path):
    rng = np.random.default_rng(4)
    with pytest.raises(ValueError, match="appears twice"):
        check_detections([_scan("000001", 1, rng), _scan("000001", 2, rng)])
    with pytest.raises(ValueError, match="list of per-scan dicts"):
        check_detections({"000001": _scan("000001", 1, rng)})
    with pytest.raises(FileNotFoundError):
        load_detections(tmp_path / "none.pkl")
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a readable pickle"):
        load_detections(tmp_path / "bad.pkl")
    with pytest.raises(ValueError, match="unknown detection file type"):
        save_detections([], tmp_path / "x.json")


def test_select_boxes_filters_per_box_fields_only():
    rng = np.random.default_rng(5)
    d = _scan("000003", 4, rng)
    d["metadata"] = {"k": 1}
    d["image_shape"] = np.array([375, 1242])
    mask = np.array([True, False, True, False])
    s = select_boxes(d, mask)
    for k in ("name", "score", "boxes_lidar", "bbox", "location", "pred_labels", "cls_pred"):
        assert np.array_equal(s[k], np.asarray(d[k])[mask])
    assert s["metadata"] is d["metadata"] and np.array_equal(s["image_shape"], d["image_shape"])
    assert s["frame_id"] == "000003"
