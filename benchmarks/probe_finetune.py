"""Probe: one factor of the self-training fine-tune changed, the rest of a
finished demo run fixed (docs/experiments/2026-12-18-cyclist-fine-tune.md).

    python benchmarks/probe_finetune.py --demo rote-out --out probe-nogts \\
        --runs rote-da vanilla --set data.augment.gt_sampling.enabled=false

Links the finished run's stages that come before self-training (worlds,
PP-scores, source model, No Adaptation) into the new folder's cache and
runs the named self-training runs again with every fine-tune's detector
config changed by ``--set KEY=VALUE`` (dotted keys, YAML values). Run
``truth`` fine-tunes on the target train split's true labels instead of
pseudo-labels (the ceiling of what a round can reach). ``--caps target``
sets PO-F's caps from the target's own detections instead of the source's
class rates (see _target_counts). ``--train-seed K``
reuses a folder of benchmarks/probe_training_seed.py. Prints AP_BEV strict
0-80 m per round.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import yaml

REUSED = ("source", "target", "ppscore", "source_model", "no_adaptation", "source_val")
CLASSES = ("Car", "Pedestrian", "Cyclist")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", type=Path, required=True, help="a finished `rote demo` folder (its cache is reused)")
    p.add_argument("--out", type=Path, required=True, help="the probe's own demo folder")
    p.add_argument("--runs", nargs="+", default=["rote-da"], help="self-training runs (ADAPT_RUNS names, or truth)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a fine-tune config change")
    p.add_argument(
        "--pof-dropped",
        choices=("background", "ignore"),
        default="background",
        help="Rote-DA's detections that FB-F keeps and PO-F's cap drops: background (the method) or ignored boxes",
    )
    p.add_argument(
        "--caps",
        choices=("source", "target"),
        default="source",
        help="PO-F's caps: the source's class rates (the method) or estimated from the target's detections",
    )
    p.add_argument("--rounds", type=int, default=None, help="self-training rounds (default: the preset's)")
    p.add_argument("--train-seed", type=int, default=None, help="the source model's train.seed of the reused run")
    p.add_argument("--preset", default="small", help="the demo preset of the reused run (default small)")
    p.add_argument("--seed", type=int, default=0, help="the `rote demo --seed` of the reused run (default 0)")
    args = p.parse_args()
    changes = [_parse_change(text) for text in args.set]

    import rote.adapt
    import rote.apps.demo.settings as settings_mod
    import rote.apps.demo.stages as stages
    import rote.training.trainer as trainer
    from rote.apps.demo import demo_settings, model_config, run_demo

    _link_stages(args.demo, args.out)
    if args.train_seed is not None:

        def seeded(settings):
            cfg = model_config(settings)
            cfg["train"]["seed"] = args.train_seed
            return cfg

        stages.model_config = seeded  # the stage graph builds the detector config through this name

    resolve = trainer._resolve_config

    def changed(config, init_ckpt, *rest):
        det, cfg, pipe = resolve(config, init_ckpt, *rest)
        if init_ckpt is not None:  # a fine-tune (only self-training runs here)
            for keys, value in changes:
                _set(cfg, keys, value)
            pipe = trainer.pipeline_config(cfg)
        return det, cfg, pipe

    trainer._resolve_config = changed
    make = rote.adapt._make_pseudo_labels

    def truth_or_made(loop, rnd, dets):
        if "adapt-truth" in str(loop.run.folder):
            return _true_labels(loop.train_set, [d["frame_id"] for d in dets]), ""
        if loop.method == "rote-da" and args.caps == "target":
            counts = _target_counts(dets, args.out)
            print(f"round {rnd.number}: target-estimated objects {counts}")
            loop = dataclasses.replace(loop, source_counts=counts, source_scenes=len(dets))
        pseudo, report = make(loop, rnd, dets)
        if loop.method == "rote-da" and args.pof_dropped == "ignore":
            pseudo = _with_dropped_ignored(pseudo, dets, rote.adapt.load_decisions(rnd.filters))
        return pseudo, report

    rote.adapt._make_pseudo_labels = truth_or_made
    settings_mod.ADAPT_RUNS["truth"] = {"method": "vanilla"}

    s = demo_settings(args.preset, seed=args.seed)
    if args.rounds is not None:
        s["rounds"] = args.rounds
    s["runs"] = ["rote-da"] + [r for r in args.runs if r != "rote-da"]
    t = time.perf_counter()
    res = run_demo(args.out, s, progress=False, report=False, only=[f"adapt-{r}" for r in args.runs])
    print(f"changes: {args.set or 'none'}; {time.perf_counter() - t:.0f} s")
    for name in ["no_adaptation"] + [f"adapt-{r}" for r in args.runs]:
        folder = args.out / "cache" / res["stages"][name]["folder"]
        if name == "no_adaptation":
            ap = json.loads((folder / "stage.json").read_text())["info"]["ap_bev_0_80"]
            print(f"{name}: " + " / ".join(f"{c} {v:.1f}" for c, v in ap.items()))
            continue
        for line in (folder / "run" / "log.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if "ap_bev_r40_strict" in rec:
                ap = {c: v["0-80"] for c, v in rec["ap_bev_r40_strict"].items()}
                print(f"{name} R{rec['round']}: " + " / ".join(f"{c} {v:.1f}" for c, v in ap.items()))


def _parse_change(text: str):
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise SystemExit(f"--set {text!r}: expected KEY=VALUE")
    return key.split("."), yaml.safe_load(value)


def _set(cfg: dict, keys: list, value) -> None:
    node = cfg
    for k in keys[:-1]:
        node = node[k]
    if keys[-1] not in node:
        raise SystemExit(f"--set: the config has no key {'.'.join(keys)}")
    node[keys[-1]] = value


def _link_stages(done: Path, out: Path) -> None:
    (out / "cache").mkdir(parents=True, exist_ok=True)
    for name in REUSED:
        found = sorted((done / "cache").glob(f"{name}-*"))
        if not found:
            raise SystemExit(f"{done}: no finished {name} stage in its cache")
        link = out / "cache" / found[0].name
        if not link.exists():
            link.symlink_to(found[0].resolve(), target_is_directory=True)


def _with_dropped_ignored(pseudo, dets, decisions) -> list:
    """The pseudo-labels plus, as ignored boxes, the detections FB-F kept
    and PO-F's cap dropped."""
    import numpy as np

    from rote.data.detections import select_boxes

    by_frame = {str(d["frame_id"]): d for d in dets}
    out = []
    for p in pseudo:
        fid = str(p["frame_id"])
        dec = decisions[fid]
        dropped = select_boxes(by_frame[fid], dec["fbf"] & ~dec["pof"] & ~dec["final"])
        n, m = len(p["name"]), len(dropped["name"])
        merged = {
            "frame_id": p["frame_id"],
            "boxes_lidar": np.concatenate([np.asarray(p["boxes_lidar"]).reshape(-1, 7), dropped["boxes_lidar"]]),
            "name": np.concatenate([np.asarray(p["name"]), dropped["name"]]),
            "score": np.concatenate([np.asarray(p["score"]), dropped["score"]]),
            "ignored": np.concatenate([np.zeros(n, bool), np.ones(m, bool)]),
        }
        out.append(merged)
    return out


def _target_counts(dets, out: Path, min_score: float = 0.5) -> dict:
    """Objects per class in the target's pseudo-labelled scans, estimated
    from the detections: the source model's detections scoring >= min_score
    on the held-out source-domain world (the demo's source_val stage),
    divided by that world's true boxes, give its detections per true object
    in each class; the target's detections over that ratio estimate the
    target's objects. (Caps = beta x this estimate.)"""
    import numpy as np

    from rote.data import KittiDataset
    from rote.data.detections import load_detections

    folder = sorted((out / "cache").glob("source_val-*"))[0]
    home = KittiDataset(folder / "data", "trainval")
    home_dets = load_detections(folder / "val_result.pkl")
    counts = {}
    for c in CLASSES:
        truth = sum(int(np.count_nonzero(home.labels(str(d["frame_id"])).names == c)) for d in home_dets)
        found = sum(int(np.count_nonzero((d["name"] == c) & (d["score"] >= min_score))) for d in home_dets)
        target = sum(int(np.count_nonzero((d["name"] == c) & (d["score"] >= min_score))) for d in dets)
        counts[c] = round(target * truth / max(found, 1), 1)
    return counts


def _true_labels(dataset, frame_ids) -> list:
    """The scans' true Car / Pedestrian / Cyclist boxes as pseudo-labels."""
    import numpy as np

    out = []
    for fid in frame_ids:
        boxes, names = dataset.boxes(fid, classes=("Car", "Pedestrian", "Cyclist"))
        out.append({"frame_id": fid, "boxes_lidar": boxes, "name": names, "score": np.ones(len(boxes))})
    return out


if __name__ == "__main__":
    main()
