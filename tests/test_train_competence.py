"""In-domain competence of the `small` detectors (slow: tens of minutes on 2
CPU cores each; run with ROTE_SLOW=1).

Simulates the built-in kitti-like world (seed 0, the preset's 5 drives of
500 m), trains a detector's `small` config on its train split, predicts its
val split and requires Car AP_BEV (R40, strict IoU 0.7, 0-80 m, Rote-DA's
depth-range convention) of at least the detector's bar. ROTE_EPOCHS
overrides the configs' epochs; ROTE_COMPETENCE_DIR keeps the world and the
runs there (reused when present) instead of a temporary folder;
ROTE_DETECTORS (comma-separated) picks the detectors.
"""

import os
from pathlib import Path

import pytest

# Car AP_BEV R40 strict 0-80 m that each `small` detector must reach on
# kitti-like val: one bar for both, what a usable car detector gives there.
BARS = {"pointrcnn": 60.0, "pvrcnn": 60.0}
RUNS = {"pointrcnn": "run_small", "pvrcnn": "run_pvrcnn_small"}

pytestmark = pytest.mark.skipif(os.environ.get("ROTE_SLOW") != "1", reason="slow: set ROTE_SLOW=1 to run")


def _wanted(detector: str) -> bool:
    chosen = os.environ.get("ROTE_DETECTORS")
    return chosen is None or detector in chosen.split(",")


@pytest.mark.parametrize("detector", sorted(BARS))
def test_small_is_a_competent_car_detector(tmp_path, detector):
    if not _wanted(detector):
        pytest.skip(f"ROTE_DETECTORS leaves out {detector}")
    from rote.apps.cli import main
    from rote.data import KittiDataset
    from rote.data.detections import load_detections
    from rote.eval import annotations as eval_io
    from rote.eval.kitti import evaluate_by_range

    base = Path(os.environ.get("ROTE_COMPETENCE_DIR", tmp_path))
    world, run = base / "kitti", base / RUNS[detector]
    result = base / ("val_result.pkl" if detector == "pointrcnn" else f"val_result_{detector}.pkl")
    if not (world / "traversals.json").is_file():
        assert main(["simulate", "--preset", "kitti-like", "--seed", "0", "--out", str(world), "--no-progress"]) == 0
    train = [
        "train",
        "--detector",
        detector,
        "--config",
        "small",
        "--dataset",
        str(world),
        "--out",
        str(run),
        "--no-progress",
    ]
    if os.environ.get("ROTE_EPOCHS"):
        train += ["--epochs", os.environ["ROTE_EPOCHS"]]
    assert main(train) == 0
    assert (
        main(
            [
                "predict",
                "--ckpt",
                str(run / "model.pt"),
                "--dataset",
                str(world),
                "--split",
                "val",
                "--out",
                str(result),
                "--no-progress",
            ]
        )
        == 0
    )

    dets = load_detections(result)
    ds = KittiDataset(world, "val")
    gt = eval_io.read_label_dir(ds.data_dir / "label_2", [d["frame_id"] for d in dets])
    res = evaluate_by_range(gt, dets, ["Car", "Pedestrian", "Cyclist"])
    print(res.table(recall_points=(40,)))
    ap = res.ap("bev", "Car", "0-80", recall_points=40, overlap="strict")
    bar = BARS[detector]
    assert ap >= bar, f"{detector}: Car AP_BEV R40 strict 0-80 m = {ap:.1f}, below the bar of {bar}"
