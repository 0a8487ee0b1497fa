"""In-domain competence of the `small` PointRCNN (slow: tens of minutes on 2
CPU cores; run with ROTE_SLOW=1).

Simulates the built-in kitti-like world (seed 0, the preset's 5 drives of
500 m), trains `small` on its train split, predicts its val split and
requires Car AP_BEV (R40, strict IoU 0.7, 0-80 m, Rote-DA's depth-range
convention) of at least BAR. ROTE_EPOCHS overrides the config's epochs;
ROTE_COMPETENCE_DIR keeps the world and the run there (reused when
present) instead of a temporary folder.
"""

import os
from pathlib import Path

import pytest

BAR = 60.0

pytestmark = pytest.mark.skipif(os.environ.get("ROTE_SLOW") != "1", reason="slow: set ROTE_SLOW=1 to run")


def test_small_is_a_competent_car_detector(tmp_path):
    from rote.cli import main
    from rote.data import KittiDataset
    from rote.eval import io as eval_io
    from rote.eval.kitti import evaluate_by_range
    from rote.io import load_detections

    base = Path(os.environ.get("ROTE_COMPETENCE_DIR", tmp_path))
    world, run, result = base / "kitti", base / "run_small", base / "val_result.pkl"
    if not (world / "traversals.json").is_file():
        assert main(["simulate", "--preset", "kitti-like", "--seed", "0", "--out", str(world), "--no-progress"]) == 0
    train = ["train", "--config", "small", "--dataset", str(world), "--out", str(run), "--no-progress"]
    if os.environ.get("ROTE_EPOCHS"):
        train += ["--epochs", os.environ["ROTE_EPOCHS"]]
    assert main(train) == 0
    assert main(["predict", "--ckpt", str(run / "model.pt"), "--dataset", str(world), "--split", "val",
                 "--out", str(result), "--no-progress"]) == 0
    dets = load_detections(result)
    ds = KittiDataset(world, "val")
    gt = eval_io.read_label_dir(ds.data_dir / "label_2", [d["frame_id"] for d in dets])
    res = evaluate_by_range(gt, dets, ["Car", "Pedestrian", "Cyclist"])
    print(res.table(recall_points=(40,)))
    ap = res.ap("bev", "Car", "0-80", recall_points=40, overlap="strict")
    assert ap >= BAR, f"Car AP_BEV R40 strict 0-80 m = {ap:.1f}, below the bar of {BAR}"
