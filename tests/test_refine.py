"""rote.method.refine: FB-F and PO-F against slow direct implementations, edge
cases, and refine() / `rote refine` on a small simulated lyft-like world
with the simulated noisy detector."""

import dataclasses
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rote
from rote.method.refine import (
    KITTI_COUNTS,
    KITTI_SCENES,
    class_caps,
    fb_filter,
    fb_percentiles,
    po_filter,
    po_masks,
    refine,
)

# Where the imported rote lives (the installed package in CI): subprocesses
# must import the same one.
ROOT = Path(rote.__file__).resolve().parents[1]


# --------------------------------------------------------------------------- slow references


def _inside(p, b):
    c, s = np.cos(b[6]), np.sin(b[6])
    d = p[:, :3].astype(np.float64) - b[:3]
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) < b[3] / 2) & (np.abs(ly) < b[4] / 2) & (np.abs(d[:, 2]) <= b[5] / 2)


def _fb_direct(points, tau, boxes, percentile, threshold, assignment):
    keep = []
    taken = np.zeros(len(points), bool)
    for b in boxes:
        m = _inside(points, b)
        if assignment == "first":
            m &= ~taken
            taken |= m
        vals = tau[m].astype(np.float64)
        keep.append(len(vals) > 0 and not np.percentile(vals, percentile) > threshold)
    return np.array(keep, bool)


def _random_scan(rng, n_points=3000, n_boxes=40):
    pts = np.column_stack([rng.uniform(-30, 30, (n_points, 2)), rng.uniform(-2, 1, n_points)]).astype(np.float32)
    boxes = np.column_stack(
        [
            rng.uniform(-28, 28, (n_boxes, 2)),
            rng.uniform(-1.5, 0.5, n_boxes),
            rng.uniform(0.5, 6, n_boxes),
            rng.uniform(0.5, 3, n_boxes),
            rng.uniform(0.5, 2, n_boxes),
            rng.uniform(-np.pi, np.pi, n_boxes),
        ]
    )
    # PP-scores with spatial structure so that boxes land on both sides of the threshold.
    tau = (0.5 + 0.5 * np.sin(pts[:, 0] / 4) * np.cos(pts[:, 1] / 5)).astype(np.float32)
    tau = np.clip(tau + rng.normal(0, 0.1, n_points).astype(np.float32), 0, 1)
    return pts, tau, boxes


@pytest.mark.parametrize("assignment", ["all", "first"])
def test_fb_filter_against_direct(assignment):
    rng = np.random.default_rng(0)
    kept = total = 0
    for trial in range(25):
        pts, tau, boxes = _random_scan(rng, n_boxes=int(rng.integers(1, 60)))
        q = float(rng.choice([0, 20, 50, 73.5, 100]))
        thr = float(rng.uniform(0.3, 0.7))
        got = fb_filter(pts, tau, boxes, percentile=q, threshold=thr, assignment=assignment)
        want = _fb_direct(pts, tau, boxes, q, thr, assignment)
        np.testing.assert_array_equal(got, want)
        kept += got.sum()
        total += len(got)
    assert 0.2 < kept / total < 0.8  # the test exercises both outcomes


def test_fb_percentiles_match_numpy():
    rng = np.random.default_rng(1)
    pts, tau, boxes = _random_scan(rng)
    for q in (0, 12.5, 20, 50, 99, 100):
        got = fb_percentiles(pts, tau, boxes, percentile=q)
        for k, b in enumerate(boxes):
            vals = tau[_inside(pts, b)].astype(np.float64)
            if len(vals):
                assert got[k] == np.percentile(vals, q)  # the same arithmetic, bit for bit
            else:
                assert np.isnan(got[k])


def test_fb_filter_edge_cases():
    pts = np.array([[0, 0, 0], [0.2, 0, 0], [10, 10, 0]], np.float32)
    tau = np.array([0.1, 0.9, 0.2], np.float32)
    assert fb_filter(pts, tau, np.zeros((0, 7))).shape == (0,)  # no detections
    empty_box = [[50, 50, 0, 2, 2, 2, 0]]
    assert not fb_filter(pts, tau, empty_box)[0]  # a box with no points is dropped
    box = [[0.1, 0, 0, 1, 1, 1, 0]]  # holds points 0 and 1: p20 = 0.1 + 0.2 * 0.8 = 0.26
    assert fb_filter(pts, tau, box)[0]
    assert fb_filter(pts, tau, box, percentile=50)[0]  # the median, ~0.5, is not larger than 0.5: kept
    assert not fb_filter(pts, tau, box, percentile=60)[0]  # 0.58 > 0.5: dropped
    assert fb_filter(pts, tau, box, percentile=60, threshold=0.6)[0]
    assert not fb_filter(pts, np.full(3, 0.5000001, np.float32), box, percentile=0)[0]
    assert fb_filter(pts, np.full(3, 0.5, np.float32), box, percentile=0)[0]  # equal to the threshold: kept
    # "first": the second, overlapping box gets no point and is dropped; "all" shares them.
    two = [[0.1, 0, 0, 1, 1, 1, 0], [0.1, 0, 0, 1.2, 1.2, 1, 0]]
    assert fb_filter(pts, tau, two, assignment="all").tolist() == [True, True]
    assert fb_filter(pts, tau, two, assignment="first").tolist() == [True, False]
    # No points at all in the scan.
    assert fb_filter(np.zeros((0, 3)), np.zeros(0), box).tolist() == [False]


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(ppscore=np.array([0.1, np.nan, 0.2])), "non-finite PP-score"),
        (dict(ppscore=np.array([0.1, 0.2])), "one PP-score per point"),
        (dict(percentile=120), "percentile"),
        (dict(threshold=float("nan")), "threshold"),
        (dict(assignment="best"), "assignment"),
        (dict(boxes=[[0, 0, 0, 1, 1]]), "shape"),
        (dict(points=np.array([[np.inf, 0, 0], [0, 0, 0], [1, 1, 1]])), "non-finite"),
    ],
)
def test_fb_filter_bad_input(kwargs, msg):
    args = dict(points=np.zeros((3, 3)), ppscore=np.zeros(3), boxes=[[0, 0, 0, 1, 1, 1, 0]])
    args.update(kwargs)
    with pytest.raises(ValueError, match=msg):
        fb_filter(**args)


# --------------------------------------------------------------------------- PO-F


def test_class_caps():
    caps = class_caps(target_scenes=11873)
    for c, n in KITTI_COUNTS.items():
        assert caps[c] == int(0.333 * n / KITTI_SCENES * 11873)
    assert caps == {"Car": 15291, "Pedestrian": 2350, "Cyclist": 781}  # 0.333 * 3.8677 * 11873 = 15291.8, ...
    assert class_caps({"Car": 100}, 10, 7, beta=0.5) == {"Car": 35}
    assert class_caps({"Car": 100, "Truck": 0}, 10, 0) == {"Car": 0, "Truck": 0}
    for bad in (
        dict(target_scenes=None),
        dict(target_scenes=-1),
        dict(target_scenes=5, beta=-0.1),
        dict(target_scenes=5, source_scenes=0),
        dict(target_scenes=5, source_counts={"Car": -3}),
        dict(target_scenes=5, source_counts=[1, 2]),
    ):
        with pytest.raises(ValueError):
            class_caps(**bad)


def _dets(rng, n_scans, max_boxes, classes=("Car", "Pedestrian", "Cyclist", "Van"), quantise=False):
    out = []
    for i in range(n_scans):
        n = int(rng.integers(0, max_boxes + 1))
        s = rng.random(n)
        if quantise:
            s = np.round(s * 5) / 5  # many ties
        out.append(
            {
                "frame_id": f"{i:06d}",
                "name": np.array(classes)[rng.integers(0, len(classes), n)].astype(str),
                "score": s,
                "boxes_lidar": np.tile([0, 0, 0, 1, 1, 1, 0.0], (n, 1)),
                "extra": rng.random(n),
            }
        )
    return out


def _po_direct(dets, caps, rule):
    lower = {k.lower(): v for k, v in caps.items()}
    flat = [
        (float(d["score"][j]), i, j, str(d["name"][j]).lower())
        for i, d in enumerate(dets)
        for j in range(len(d["name"]))
    ]
    keep = {(i, j): False for _, i, j, _ in flat}
    for c in {f[3] for f in flat}:
        items = [f for f in flat if f[3] == c]
        k = lower.get(c, 0)
        if rule == "top-k":
            for s, i, j, _ in sorted(items, key=lambda f: (-f[0], f[1], f[2]))[:k]:
                keep[(i, j)] = True
        else:
            ss = sorted((f[0] for f in items), reverse=True)
            t = ss[min(k, len(ss) - 1)]
            for s, i, j, _ in items:
                keep[(i, j)] = s > t
    return [np.array([keep[(i, j)] for j in range(len(d["name"]))], bool) for i, d in enumerate(dets)]


@pytest.mark.parametrize("rule", ["top-k", "threshold"])
@pytest.mark.parametrize("quantise", [False, True])
def test_po_filter_against_direct(rule, quantise):
    rng = np.random.default_rng(2)
    for trial in range(15):
        dets = _dets(rng, int(rng.integers(1, 30)), 12, quantise=quantise)
        caps = {"Car": int(rng.integers(0, 40)), "pedestrian": int(rng.integers(0, 10)), "Cyclist": 3}
        got = po_masks(dets, caps, rule=rule)
        want = _po_direct(dets, caps, rule)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
        filtered = po_filter(dets, caps, rule=rule)
        for d, f, m in zip(dets, filtered, want):
            np.testing.assert_array_equal(f["score"], d["score"][m])
            np.testing.assert_array_equal(f["extra"], d["extra"][m])  # unknown per-box fields filtered too
            assert f["frame_id"] == d["frame_id"]
        # "Van" has no statistics: no box of it survives.
        assert not any((f["name"] == "Van").any() for f in filtered)
        if rule == "top-k":
            for c, k in (("car", caps["Car"]), ("pedestrian", caps["pedestrian"])):
                n = sum((np.char.lower(d["name"]) == c).sum() for d in dets)
                assert sum((np.char.lower(f["name"]) == c).sum() for f in filtered) == min(k, n)


def test_po_filter_ties_at_the_cap():
    dets = [
        {
            "frame_id": "a",
            "name": np.array(["Car", "Car"]),
            "score": np.array([0.5, 0.9]),
            "boxes_lidar": np.zeros((2, 7)),
        },
        {
            "frame_id": "b",
            "name": np.array(["Car", "Car", "Car"]),
            "score": np.array([0.5, 0.5, 0.1]),
            "boxes_lidar": np.zeros((3, 7)),
        },
    ]
    # top-k, k = 2: 0.9 and the first 0.5 in scan order (scan a, box 0).
    m = po_masks(dets, {"Car": 2})
    assert m[0].tolist() == [True, True] and m[1].tolist() == [False, False, False]
    # threshold: score > the 3rd highest (0.5) -> only 0.9: boxes tied at the cap all go.
    m = po_masks(dets, {"Car": 2}, rule="threshold")
    assert m[0].tolist() == [False, True] and m[1].tolist() == [False, False, False]
    # k >= n: top-k keeps all; the threshold rule drops the lowest box.
    assert sum(x.sum() for x in po_masks(dets, {"Car": 9})) == 5
    assert sum(x.sum() for x in po_masks(dets, {"Car": 9}, rule="threshold")) == 4
    # The rule's old name, with a warning.
    with pytest.warns(DeprecationWarning, match="'reference' is deprecated.*'threshold'"):
        assert sum(x.sum() for x in po_masks(dets, {"Car": 9}, rule="reference")) == 4


def test_po_filter_edge_cases():
    empty = [{"frame_id": "x", "name": np.zeros(0, str), "score": np.zeros(0), "boxes_lidar": np.zeros((0, 7))}]
    out = po_filter(empty, {"Car": 3})
    assert len(out) == 1 and len(out[0]["name"]) == 0
    assert po_filter([], {"Car": 3}) == []
    with pytest.raises(ValueError, match="non-negative integer"):
        po_filter(empty, {"Car": -1})
    with pytest.raises(ValueError, match="non-negative integer"):
        po_filter(empty, {"Car": 2.5})
    with pytest.raises(ValueError, match="rule"):
        po_filter(empty, {"Car": 1}, rule="other")


# --------------------------------------------------------------------------- the simulated world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from rote.data import KittiDataset
    from rote.method.ppscore_job import run_ppscore_job
    from rote.sim import get_preset, simulate
    from rote.sim.noisy_detector import NoisyDetector

    root = tmp_path_factory.mktemp("lyft") / "lyft"
    p = get_preset("lyft-like")
    simulate(
        root,
        p,
        traversals=3,
        route_length=120,
        workers=1,
        progress=False,
        lidar=dataclasses.replace(p.lidar, azimuth_steps=900),
    )
    run_ppscore_job(root, progress=False, report=False)
    ds = KittiDataset(root)
    dets = NoisyDetector(seed=0).detect_all(ds)
    return ds, dets


def _overall(q, stage, overlap):
    rows = q[stage][overlap].values()
    tp, det, gt = (sum(r[k] for r in rows) for k in ("tp", "det", "gt"))
    return tp / det, tp / gt


def test_fbf_raises_precision_on_the_simulated_detector(world):
    ds, dets = world
    res = refine(dets, ds, pof=False, progress=False)
    q = res.report.quality
    # Measured (seeds 0-2 of the detector): loose precision 0.42-0.43 -> 0.81-0.83, recall 0.50-0.52 ->
    # 0.46-0.48 (93 % kept); strict precision 0.26-0.28 -> 0.50-0.54.
    p0, r0 = _overall(q, "input", "loose")
    p1, r1 = _overall(q, "fbf", "loose")
    print(f"FB-F, loose IoU: precision {p0:.3f} -> {p1:.3f}, recall {r0:.3f} -> {r1:.3f}")
    assert p1 >= 0.70 and p1 >= p0 + 0.25
    assert r1 >= 0.88 * r0
    ps0, rs0 = _overall(q, "input", "strict")
    ps1, rs1 = _overall(q, "fbf", "strict")
    assert ps1 >= ps0 + 0.15 and rs1 >= 0.85 * rs0
    # What FB-F removes, by the detector's own record of each box.
    out = {d["frame_id"]: d for d in res}
    kept, total = {}, {}
    for d in dets:
        if d["frame_id"] not in out:
            continue
        for k in d["sim_kind"]:
            total[k] = total.get(k, 0) + 1
        for k in out[d["frame_id"]]["sim_kind"]:
            kept[k] = kept.get(k, 0) + 1
    share = {k: kept.get(k, 0) / total[k] for k in total}
    print("kept share by kind:", {k: round(v, 3) for k, v in share.items()})
    assert share["tp"] >= 0.85  # mobile objects survive
    assert share["fp_static"] <= 0.15 and share["fp_road"] <= 0.2 and share["fp_parked"] <= 0.2
    # Parked cars that never move look like background: the method's known failure.
    assert share["tp_persistent"] <= 0.2


def _refine_direct(dets, ds, caps, order, assignment="all"):
    """FB-F with fb_filter per scan and PO-F with po_masks, composed by hand."""
    out_d, fb = [], []
    for d in dets:
        path = ds.path("ppscore", d["frame_id"])
        if not path.is_file():
            continue
        b = np.asarray(d["boxes_lidar"], np.float64)
        o = np.argsort(-np.asarray(d["score"], np.float64), kind="stable")
        m = np.zeros(len(b), bool)
        m[o] = fb_filter(ds.points(d["frame_id"]), np.load(path), b[o], assignment=assignment)
        out_d.append(d)
        fb.append(m)
    po = po_masks(out_d, caps, eligible=None if order == "independent" else fb)
    return {d["frame_id"]: f & p for d, f, p in zip(out_d, fb, po)}


@pytest.mark.parametrize("order, assignment", [("independent", "all"), ("sequential", "first")])
def test_refine_matches_composed_filters(world, order, assignment):
    ds, dets = world
    res = refine(dets, ds, order=order, assignment=assignment, chunk_size=7, workers=1, progress=False)
    rep = res.report
    n_scans = rep.scans_out
    caps = class_caps(target_scenes=n_scans)
    assert rep.caps == caps
    want = _refine_direct(dets, ds, caps, order, assignment)
    assert [d["frame_id"] for d in res] == list(want)
    by_id = {d["frame_id"]: d for d in dets}
    for d in res:
        np.testing.assert_array_equal(d["score"], by_id[d["frame_id"]]["score"][want[d["frame_id"]]])
        assert d["location"].shape == (len(d["name"]), 3)
    # The report's counts agree with the output.
    for c, row in rep.counts.items():
        assert row["final"] == sum((d["name"] == c).sum() for d in res)
        assert row["final"] <= min(row["fbf"], row["pof"]) and row["pof"] <= caps.get(c, 0)
    assert len(rep.scans_without_ppscore) == rep.scans - rep.scans_out > 0  # the job drops ends of the route
    # The per-box decisions: one entry per input scan, final = what was kept.
    assert [x["frame_id"] for x in res.decisions] == [d["frame_id"] for d in dets]
    for x, d in zip(res.decisions, dets):
        assert len(x["final"]) == len(x["fbf"]) == len(x["pof"]) == len(d["score"])
        if x["frame_id"] in want:
            np.testing.assert_array_equal(x["final"], want[x["frame_id"]])
            if order == "independent":
                np.testing.assert_array_equal(x["final"], x["fbf"] & x["pof"])
        else:
            assert not x["final"].any()
    from rote.adapt import load_decisions, save_decisions

    save_decisions(res.decisions, ds.root.parent / f"filters-{order}.npz")
    back = load_decisions(ds.root.parent / f"filters-{order}.npz")
    assert list(back) == [str(x["frame_id"]) for x in res.decisions]
    for x in res.decisions:
        for k in ("fbf", "pof", "final"):
            np.testing.assert_array_equal(back[str(x["frame_id"])][k], x[k])
    text = rep.table()
    assert "pseudo-labels" in text and "strict" in text and "loose" in text


def test_refine_options_and_missing_ppscore(world):
    ds, dets = world
    drop = refine(dets, ds, progress=False)
    keep = refine(dets, ds, missing_ppscore="keep", progress=False)
    assert keep.report.scans_out == len(dets) > drop.report.scans_out
    with pytest.raises(ValueError, match="no PP-score file"):
        refine(dets, ds, missing_ppscore="error", progress=False)
    nof = refine(dets, ds, fbf=False, pof=False, progress=False)  # nothing filtered: all scans, all boxes
    assert sum(len(d["name"]) for d in nof) == sum(len(d["name"]) for d in dets)
    assert nof.report.stages == ["input", "final"]
    explicit = refine(dets, ds, fbf=False, caps={"Car": 5}, progress=False)
    assert sum(len(d["name"]) for d in explicit) == 5 and all((d["name"] == "Car").all() for d in explicit)
    # No detections at all: a report of zeros, scans without boxes.
    empty = [
        {"frame_id": d["frame_id"], "name": np.zeros(0, "<U3"), "score": np.zeros(0), "boxes_lidar": np.zeros((0, 7))}
        for d in dets
    ]
    res = refine(empty, ds, progress=False)
    assert len(res) == drop.report.scans_out and all(len(d["name"]) == 0 for d in res)
    for bad, msg in (
        (dict(order="x"), "order"),
        (dict(beta=-1), "beta"),
        (dict(chunk_size=0), "chunk_size"),
        (dict(ppscore_dir="../x"), "ppscore_dir"),
    ):
        with pytest.raises(ValueError, match=msg):
            refine(dets, ds, progress=False, **bad)
    with pytest.raises(FileNotFoundError, match="PP-scores"):
        refine(dets, ds, ppscore_dir="nothere", progress=False)
    with pytest.raises(ValueError, match="not in"):
        refine([dict(dets[0], frame_id="999999")], ds, progress=False)


def test_refine_takes_its_settings_as_options(world):
    from rote.method.refine import RefineOptions

    ds, dets = world
    kw = dict(order="sequential", assignment="first", beta=0.5, percentile=30, chunk_size=9, workers=1)
    by_kw = refine(dets, ds, progress=False, **kw)
    opts = RefineOptions(progress=False, **kw)
    by_opts = refine(dets, ds, options=opts)
    assert pickle.dumps(list(by_opts)) == pickle.dumps(list(by_kw))
    assert by_opts.report.settings == by_kw.report.settings and by_opts.report.quality == by_kw.report.quality
    # Keyword arguments given with options replace its values.
    both = refine(dets, ds, options=opts, order="independent", percentile=20, beta=0.333)
    plain = refine(dets, ds, assignment="first", chunk_size=9, workers=1, progress=False)
    assert pickle.dumps(list(both)) == pickle.dumps(list(plain))
    # Checked once, when made; normalised.
    assert (opts.percentile, opts.beta, RefineOptions(fbf=0).fbf) == (30.0, 0.5, False)
    with pytest.raises(ValueError, match="order must be one of 'independent', 'sequential', got 'x'"):
        RefineOptions(order="x")
    with pytest.warns(DeprecationWarning) as caught:
        old = RefineOptions(order="reference", cap_rule="reference")
    assert (old.order, old.cap_rule) == ("independent", "threshold")
    assert sorted(str(w.message).split(" is ")[0] for w in caught) == ["cap_rule 'reference'", "order 'reference'"]
    with pytest.raises(ValueError, match="percentile must be in"):
        refine(dets, ds, options=opts, percentile=101)
    with pytest.raises(TypeError, match="unexpected keyword argument 'betta'"):
        refine(dets, ds, betta=0.5)
    with pytest.raises(TypeError, match="options must be a RefineOptions, got dict"):
        refine(dets, ds, options={"beta": 0.5})
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.beta = 1.0


def test_refine_bad_ppscore_file_and_resume(world, tmp_path):
    import shutil

    from rote.data import KittiDataset

    ds, dets = world
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    cds = KittiDataset(root)
    scored = [d["frame_id"] for d in dets if cds.path("ppscore", d["frame_id"]).is_file()]
    victim = cds.path("ppscore", scored[30])
    good = np.load(victim)
    bad = good.copy()
    bad[3] = np.nan
    np.save(victim, bad)
    work = tmp_path / "work"
    with pytest.raises(ValueError, match="non-finite PP-score.*rerun to resume"):
        refine(dets, cds, chunk_size=10, work_dir=work, workers=1, progress=False)
    parts = list(work.rglob("chunk_*.npz"))
    assert len(parts) == 3  # the chunks before the bad scan were kept
    np.save(victim, good[:-1])
    with pytest.raises(ValueError, match="PP-scores for a scan of"):
        refine(dets, cds, chunk_size=10, work_dir=work, workers=1, progress=False)
    np.save(victim, good)
    res = refine(dets, cds, chunk_size=10, work_dir=work, workers=1, progress=False)
    n_chunks = -(-len(dets) // 10)
    assert res.report.timings["chunks_resumed"] == 3
    assert res.report.timings["chunks_computed"] == n_chunks - 3
    fresh = refine(dets, cds, chunk_size=10, workers=1, progress=False)
    assert pickle.dumps(list(res)) == pickle.dumps(list(fresh))


def test_cli_refine(world, tmp_path):
    from rote.data.detections import load_detections, save_detections

    ds, dets = world
    det_path = save_detections(dets, tmp_path / "result.pkl")
    out = tmp_path / "pseudo.pkl"
    cmd = [
        sys.executable,
        "-m",
        "rote",
        "refine",
        "--detections",
        str(det_path),
        "--dataset",
        str(ds.root),
        "--out",
        str(out),
        "--workers",
        "2",
        "--chunk-size",
        "20",
        "--no-progress",
        "--report-json",
        str(tmp_path / "rep.json"),
    ]
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 0, r.stderr
    assert "FB-F" in r.stdout and "precision / recall" in r.stdout and "wrote" in r.stdout
    api = refine(dets, ds, progress=False)
    got = load_detections(out)
    assert [d["frame_id"] for d in got] == [d["frame_id"] for d in api]
    for a, b in zip(got, api):
        np.testing.assert_array_equal(a["boxes_lidar"], b["boxes_lidar"])
    assert not any(p.name.endswith(".work") for p in tmp_path.iterdir())  # partial results cleaned up
    r = subprocess.run(cmd[:-2] + ["--beta", "-2"], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and "beta" in r.stderr and "Traceback" not in r.stderr


def test_source_statistics_count_the_labels(world):
    from rote.method.refine import source_statistics

    ds = world[0] if isinstance(world, tuple) else world
    counts, scenes = source_statistics(ds)
    assert scenes == len(ds.frame_ids)
    direct = {c: sum(int((ds.labels(f).names == c).sum()) for f in ds.frame_ids) for c in counts}
    assert counts == direct and counts["Car"] > 0
    caps = class_caps(counts, scenes, target_scenes=100, beta=0.5)
    assert caps["Car"] == pytest.approx(0.5 * counts["Car"] / scenes * 100, abs=1)
