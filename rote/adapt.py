"""Self-training on an unlabelled target domain (docs/method.md §5): each round
predicts on the target training scans, turns the detections into
pseudo-labels, fine-tunes on them and evaluates on the target validation
scans.

Methods:

* ``rote-da``: pseudo-labels refined by PO-F and FB-F (:func:`rote.method.refine.refine`),
  fine-tuning with FB-S on the point head (``fbf``, ``pof``, ``fbs`` switch
  each part off, for the paper's ablation). PV-RCNN has no point
  classification stage for FB-S: there rote-da is PO-F + FB-F (docs/method.md §5);
* ``vanilla``: every detection scoring at least ``score_threshold``, no filtering;
* ``st3d``: ST3D's pseudo-label machinery (score thresholds and the memory
  bank with consistency ensembling, :mod:`rote.method.baselines`).

The detector (PointRCNN or PV-RCNN) is the source checkpoint's. Fine-tuning
starts from the source checkpoint every round (the authors'
code: only the pseudo-labels carry progress) or, with ``continue_weights``,
from the previous round's model.

Run folder (``out``)::

    adapt.json                 the settings (a rerun must match them)
    round_00/                  the source model on the target val scans (no adaptation)
    round_RR/detections.pkl    the previous model on the target train scans
    round_RR/pseudo.pkl        the pseudo-labels (+ refine_report.txt; filters.npz: which detections
                               FB-F and PO-F kept, Rote-DA only)
    round_RR/train/            the fine-tuning run (rote train layout; model.pt)
    round_RR/val_result.pkl    the round's model on the target val scans
    round_RR/eval.json         the depth-range AP table (rote eval --by-range)
    round_RR/round.json        written last: the round is done
    log.jsonl                  one record per round
    rounds.png                 AP_BEV (R40, strict, 0-80 m) per class over rounds

A rerun after a crash skips finished rounds and finished steps of the
unfinished one (fine-tuning resumes from its last epoch checkpoint).

Under torchrun every rank predicts its share of the scans and trains
(:mod:`rote.training.distributed`); rank 0 alone refines, evaluates and
writes the round's files while the others wait at a barrier.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from rote.utils.atomic import atomic_write_bytes, atomic_write_text
from rote.utils.checks import as_positive_number
from rote.utils.lockfile import holds_folder_lock

METHODS = ("rote-da", "vanilla", "st3d")


def _eval_round(model_path, target, split, out_dir: Path, *, device, progress, batch_size=4, trust=False) -> dict:
    from rote.data import KittiDataset
    from rote.data.detections import load_detections
    from rote.eval import annotations as eval_io
    from rote.eval.kitti import evaluate_by_range
    from rote.models import load_model
    from rote.training import distributed, predict_to_file

    res_path = out_dir / "val_result.pkl"
    ds = KittiDataset(target, split)
    if res_path.is_file():
        dets = load_detections(res_path)
    else:
        model = load_model(model_path, map_location=device or "cpu", trust=trust)
        dets = predict_to_file(model, ds, res_path, batch_size=batch_size, device=device, progress=progress)
    if not distributed.current_world().is_main:
        return {}  # rank 0 evaluates
    gt = eval_io.read_label_dir(ds.data_dir / "label_2", [str(d["frame_id"]) for d in dets])
    classes = sorted(
        {str(n) for a in gt for n in a["name"]} & {"Car", "Pedestrian", "Cyclist"},
        key=["Car", "Pedestrian", "Cyclist"].index,
    ) or ["Car"]
    result = evaluate_by_range(gt, dets, classes)
    table = result.table(recall_points=(40,))
    atomic_write_text(out_dir / "eval.json", json.dumps(result.to_dict(), indent=1))
    atomic_write_text(out_dir / "eval.txt", table + "\n")
    summary = {
        c: {
            r: result.ap(m, c, r, recall_points=40, overlap="strict")
            for r in ("0-30", "30-50", "50-80", "0-80")
            for m in ("bev",)
        }
        for c in classes
    }
    return {"table": table, "ap_bev_r40_strict": summary}


def _labels_dict(pseudo) -> dict:
    """{frame_id: (boxes, names, ignored)} for the trainer; ``ignored`` from
    ST3D's pseudo-labels, all False otherwise."""
    out = {}
    for d in pseudo:
        boxes = np.asarray(d["boxes_lidar"], dtype=np.float64).reshape(-1, 7)
        ignored = np.asarray(d.get("ignored", np.zeros(len(boxes), bool)), bool)
        out[str(d["frame_id"])] = (boxes, np.asarray(d["name"]).astype(str), ignored)
    return out


def _settings(**kw) -> dict:
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in kw.items()}


@holds_folder_lock("out")  # one run per folder
def adapt(
    source_ckpt,
    target,
    out,
    *,
    rounds=10,
    method="rote-da",
    fbf=True,
    pof=True,
    fbs=None,
    continue_weights=False,
    epochs_per_round=1,
    train_split="train",
    val_split="val",
    beta=0.333,
    percentile=20,
    threshold=0.5,
    score_threshold=0.6,
    max_scans=None,
    device=None,
    progress=True,
    batch_size=4,
    source_counts=None,
    source_scenes=None,
    detector=None,
    lr=None,
    trust_checkpoint=False,
    eval_rounds="all",
) -> list[dict]:
    """Run (or resume) the self-training loop; returns one record per round
    (round 0 is the source model). See the module docstring for the files.

    `detector`: ``"pointrcnn"`` or ``"pvrcnn"``, checked against the source
    checkpoint (default: the checkpoint's). `fbs`: FB-S in rote-da's
    fine-tuning; None means on where the detector has it (PointRCNN) and off
    otherwise; True with PV-RCNN is a ValueError.

    `lr`: the fine-tuning's one-cycle maximum learning rate (default: the
    source checkpoint's ``train.lr``: 1.5e-3 in the PointRCNN configs, as in
    docs/method.md §5; 0.01 / 3e-3 in PV-RCNN's paper / small). A target set
    of a hundred scans gives one epoch only ~50 steps: at those rates such a
    round moves the model further from the source model than its
    pseudo-labels justify (docs/demo.md, "Presets").

    `source_counts` / `source_scenes`: the source domain's ground-truth
    objects per class and number of scans for PO-F's caps (docs/method.md §3.2; see
    :func:`rote.method.refine.source_statistics`); default: KITTI's train split.

    `eval_rounds`: ``"all"`` evaluates every round on the target's val
    split; ``"last"`` only the last one (and round 0), which saves a
    prediction pass over val per round when only the outcome is wanted.
    Rounds not evaluated have no AP fields in their records.

    `trust_checkpoint`: load the source checkpoint (and the rounds' models)
    even if ``torch.load(weights_only=True)`` refuses it, which may run code
    it holds (``rote adapt --trust-checkpoint``)."""
    from rote.data import KittiDataset
    from rote.data.detections import load_detections, save_detections
    from rote.models import load_model
    from rote.models.detectors import load_checkpoint, resolve_detector
    from rote.training import distributed, predict_to_file, train

    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise ValueError(f"rounds must be a positive integer, got {rounds!r}")
    if lr is not None:
        lr = as_positive_number(lr, "lr")  # refused before any work
    if eval_rounds not in ("all", "last"):
        raise ValueError(f"eval_rounds must be 'all' or 'last', got {eval_rounds!r}")
    source_ckpt = Path(source_ckpt)
    # Read now: a clear error before any work, and the detector it holds.
    det = resolve_detector(detector, ckpt=load_checkpoint(source_ckpt, trust=trust_checkpoint))
    if fbs and not det.has_fbs:
        raise ValueError(
            f"FB-S needs PointRCNN's point classification stage; {det.label()} has none "
            "(rote-da adapts it with PO-F and FB-F only: leave FB-S out)"
        )
    out = Path(out)
    use_fbs = method == "rote-da" and (det.has_fbs if fbs is None else bool(fbs))
    tgt = KittiDataset(target, train_split)
    KittiDataset(target, val_split).check(("velodyne", "calib", "label_2"))
    train_ids = tgt.frame_ids[:max_scans] if max_scans else list(tgt.frame_ids)
    if method == "rote-da" and (fbf or use_fbs) and not tgt.has("ppscore"):
        raise FileNotFoundError(
            f"{tgt.data_dir / 'ppscore'} not found: rote-da needs the target's PP-scores "
            f"(run `rote ppscore {target}` first, or turn FB-F and FB-S off)"
        )
    settings = _settings(
        source_ckpt=source_ckpt.resolve(),
        target=Path(target).resolve(),
        detector=det.name,
        method=method,
        fbf=bool(fbf),
        pof=bool(pof),
        fbs=use_fbs,
        continue_weights=bool(continue_weights),
        epochs_per_round=int(epochs_per_round),
        train_split=train_split,
        val_split=val_split,
        beta=beta,
        percentile=percentile,
        threshold=threshold,
        score_threshold=score_threshold,
        max_scans=max_scans,
    )
    if lr is not None:
        settings["lr"] = lr
    if eval_rounds != "all":  # absent when "all": runs from before the option resume
        settings["eval_rounds"] = eval_rounds
    if source_counts is not None or source_scenes is not None:
        settings.update(source_counts=dict(source_counts or {}), source_scenes=source_scenes)
    out.mkdir(parents=True, exist_ok=True)
    spath = out / "adapt.json"
    if spath.is_file():
        old = json.loads(spath.read_text())
        old.setdefault("detector", "pointrcnn")  # runs from before PV-RCNN could be adapted
        if old != settings:
            diff = sorted(k for k in settings if old.get(k) != settings[k])
            raise ValueError(
                f"{out} holds an adaptation run with other settings ({', '.join(diff)}); use another --out"
            )
    else:
        atomic_write_text(spath, json.dumps(settings, indent=1))

    world, _ = distributed.start(device)  # under torchrun: rank 0 writes, all ranks predict and train
    progress = progress and world.is_main
    records = []
    r0 = out / "round_00"
    r0.mkdir(exist_ok=True)
    done = r0 / "round.json"
    if not done.is_file():
        ev = _eval_round(
            source_ckpt,
            target,
            val_split,
            r0,
            device=device,
            progress=progress,
            batch_size=batch_size,
            trust=trust_checkpoint,
        )
        if world.is_main:
            rec = {"round": 0, "model": str(source_ckpt), **ev, "time": time.time()}
            atomic_write_text(done, json.dumps(rec, indent=1))
            _log(out, rec)
    distributed.barrier()
    records.append(json.loads(done.read_text()))
    if progress:
        print(f"round 0 (source model):\n{records[-1]['table']}")

    for r in range(1, rounds + 1):
        rdir = out / f"round_{r:02d}"
        done = rdir / "round.json"
        if done.is_file():
            records.append(json.loads(done.read_text()))
            continue
        rdir.mkdir(exist_ok=True)
        t0 = time.perf_counter()
        prev = Path(records[-1]["model"])
        det_path = rdir / "detections.pkl"
        if det_path.is_file():
            dets = load_detections(det_path)
        else:
            model = load_model(prev, map_location=device or "cpu", trust=trust_checkpoint)
            dets = predict_to_file(
                model, tgt, det_path, frame_ids=train_ids, batch_size=batch_size, device=device, progress=progress
            )
        pseudo_path = rdir / "pseudo.pkl"
        pseudo = None
        if pseudo_path.is_file():
            pseudo = load_detections(pseudo_path)
        elif world.is_main:
            report = ""
            if method == "rote-da":
                from rote.method.refine import refine

                pseudo = refine(
                    dets,
                    tgt,
                    fbf=fbf,
                    pof=pof,
                    beta=beta,
                    percentile=percentile,
                    threshold=threshold,
                    source_counts=source_counts,
                    source_scenes=source_scenes,
                    progress=progress,
                )
                report = str(pseudo.report)
                save_decisions(pseudo.decisions, rdir / "filters.npz")
                pseudo = list(pseudo)
            elif method == "vanilla":
                from rote.method.baselines import vanilla_pseudo_labels

                pseudo = vanilla_pseudo_labels(dets, score_threshold)
            else:
                pseudo = _st3d_round(out, r)
            save_detections(pseudo, pseudo_path)
            atomic_write_text(rdir / "refine_report.txt", report + "\n")
        distributed.barrier()
        if pseudo is None:  # another rank: rank 0's pseudo-labels
            pseudo = load_detections(pseudo_path)
        labels = _labels_dict(pseudo)
        ids = [f for f in train_ids if f in labels and (not use_fbs or tgt.path("ppscore", f).is_file())]
        if not ids:
            raise ValueError(f"round {r}: no target scan has pseudo-labels")
        init = prev if continue_weights else source_ckpt
        model_path = train(
            None,
            target,
            rdir / "train",
            split=train_split,
            labels=labels,
            init=init,
            use_ppscore=use_fbs,
            epochs=epochs_per_round,
            device=device,
            progress=progress,
            frame_ids=ids,
            detector=det.name,
            lr=lr,
            trust_checkpoint=trust_checkpoint,
        )
        ev = {}
        if eval_rounds == "all" or r == rounds:
            ev = _eval_round(
                model_path, target, val_split, rdir, device=device, progress=progress, batch_size=batch_size
            )
        n_pseudo = int(sum(len(d["name"]) for d in pseudo))
        if world.is_main:
            rec = {
                "round": r,
                "model": str(model_path),
                "detections": int(sum(len(d["name"]) for d in dets)),
                "pseudo_labels": n_pseudo,
                "seconds": time.perf_counter() - t0,
                **ev,
                "time": time.time(),
            }
            atomic_write_text(done, json.dumps(rec, indent=1))
            _log(out, rec)
        distributed.barrier()
        records.append(rec if world.is_main else json.loads(done.read_text()))
        if progress:
            print(f"round {r}: {n_pseudo} pseudo-labels\n{ev.get('table', '(not evaluated)')}")
    if world.is_main:
        try:
            plot_rounds(records, out / "rounds.png", title=f"{method} on {Path(target).name}")
        except Exception as exc:
            print(f"(no plot: {exc})")
    return records


def _st3d_round(out: Path, r: int) -> list:
    """ST3D's pseudo-labels of round r: the memory bank after the detections
    of rounds 1..r (replayed from their detections.pkl, so a resumed run
    rebuilds the same bank without storing it)."""
    from rote.data.detections import load_detections
    from rote.method.baselines import ST3DMemoryBank

    bank = ST3DMemoryBank()
    pseudo = []
    for k in range(1, r + 1):
        pseudo = bank.update(load_detections(out / f"round_{k:02d}" / "detections.pkl"))
    return pseudo


def save_decisions(decisions, path: Path) -> None:
    """:attr:`rote.method.refine.PseudoLabels.decisions` as one .npz (no pickle):
    frame ids, detections per scan and the concatenated masks."""
    import io

    cat = {
        k: np.concatenate([d[k] for d in decisions]) if decisions else np.zeros(0, bool)
        for k in ("fbf", "pof", "final")
    }
    buf = io.BytesIO()
    np.savez(
        buf,
        frame_id=np.array([str(d["frame_id"]) for d in decisions]),
        count=np.array([len(d["final"]) for d in decisions], np.int64),
        **cat,
    )
    atomic_write_bytes(path, buf.getvalue())


def load_decisions(path: Path) -> dict:
    """{frame id: {"fbf", "pof", "final": masks of the scan's detections}} of :func:`save_decisions`."""
    with np.load(path, allow_pickle=False) as z:
        ends = np.cumsum(z["count"])
        starts = ends - z["count"]
        return {str(f): {k: z[k][a:b] for k in ("fbf", "pof", "final")} for f, a, b in zip(z["frame_id"], starts, ends)}


def evaluated(records: list[dict]) -> list[dict]:
    """The round records that carry AP (all of them unless ``eval_rounds="last"``)."""
    return [rec for rec in records if "ap_bev_r40_strict" in rec]


def _log(out: Path, rec: dict) -> None:
    line = {k: v for k, v in rec.items() if k != "table"}
    with open(out / "log.jsonl", "a", encoding="utf-8") as f:
        f.write(json.dumps(line) + "\n")


def plot_rounds(records, png, title="") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rote.utils.atomic import atomic_open

    fig, ax = plt.subplots(figsize=(6, 4))
    records = evaluated(records)
    classes = list(records[0]["ap_bev_r40_strict"])
    rounds = [rec["round"] for rec in records]
    for c in classes:
        ax.plot(rounds, [rec["ap_bev_r40_strict"].get(c, {}).get("0-80", np.nan) for rec in records], "o-", label=c)
    ax.set_xlabel("self-training round (0 = source model)")
    ax.set_ylabel("AP_BEV R40, strict IoU, 0-80 m (%)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_open(png, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return Path(png)
