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

Run folder (``out``; :class:`AdaptRun` knows the paths)::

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

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rote.utils.atomic import atomic_write_bytes, atomic_write_text
from rote.utils.checks import as_positive_number
from rote.utils.lockfile import holds_folder_lock

METHODS = ("rote-da", "vanilla", "st3d")
# A round is evaluated on those of these classes that the val labels have.
EVAL_CLASSES = ("Car", "Pedestrian", "Cyclist")
RANGES = ("0-30", "30-50", "50-80", "0-80")


# --------------------------------------------------------------------------- the run folder


@dataclass(frozen=True)
class EvalFolder:
    """A folder with one model's evaluation on a val split: its detections
    (``val_result.pkl``) and their AP by depth range (``eval.json``, and the
    text table ``eval.txt``). Each round of an adaptation run is one, and so
    is each evaluated stage of ``rote demo``."""

    folder: Path

    def __post_init__(self):
        object.__setattr__(self, "folder", Path(self.folder))

    @property
    def val_result(self) -> Path:
        return self.folder / "val_result.pkl"

    @property
    def eval_json(self) -> Path:
        return self.folder / "eval.json"

    @property
    def eval_txt(self) -> Path:
        return self.folder / "eval.txt"


@dataclass(frozen=True)
class AdaptRound(EvalFolder):
    """``round_RR/`` of an adaptation run (the module docstring lists its files)."""

    number: int

    @property
    def detections(self) -> Path:
        """The previous round's model on the target train scans."""
        return self.folder / "detections.pkl"

    @property
    def pseudo(self) -> Path:
        return self.folder / "pseudo.pkl"

    @property
    def filters(self) -> Path:
        """Which detections FB-F and PO-F kept (Rote-DA only; :func:`save_decisions`)."""
        return self.folder / "filters.npz"

    @property
    def refine_report(self) -> Path:
        return self.folder / "refine_report.txt"

    @property
    def train(self) -> Path:
        """The fine-tuning run (the layout of ``rote train``)."""
        return self.folder / "train"

    @property
    def model(self) -> Path:
        return self.train / "model.pt"

    @property
    def done(self) -> Path:
        """round.json, the round's record, written last: the round is done."""
        return self.folder / "round.json"

    def record(self) -> dict:
        return json.loads(self.done.read_text())


class AdaptRun:
    """The layout of an adaptation run folder (the module docstring):
    ``AdaptRun(out).round(2).pseudo`` is ``out/round_02/pseudo.pkl``."""

    def __init__(self, folder):
        self.folder = Path(folder)

    def __repr__(self) -> str:
        return f"AdaptRun({str(self.folder)!r})"

    @property
    def settings(self) -> Path:
        return self.folder / "adapt.json"

    @property
    def log(self) -> Path:
        return self.folder / "log.jsonl"

    @property
    def plot(self) -> Path:
        return self.folder / "rounds.png"

    def round(self, number: int) -> AdaptRound:
        return AdaptRound(self.folder / f"round_{number:02d}", number)

    def records(self) -> list[dict]:
        """round.json of every finished round, in order."""
        return [json.loads(p.read_text()) for p in sorted(self.folder.glob("round_*/round.json"))]


# --------------------------------------------------------------------------- predict and evaluate


def predict_once(model_path, dataset, path, *, frame_ids=None, device=None, progress=True, batch_size=4, trust=False):
    """The detections of the checkpoint `model_path` on `dataset` (a
    :class:`rote.data.KittiDataset`; `frame_ids`: some of its scans),
    predicted into `path`, or read from it where an earlier run left it.
    Under torchrun every rank predicts its share and the ranks other than 0
    get None (:func:`rote.training.predict_to_file`)."""
    from rote.data.detections import load_detections
    from rote.models import load_model
    from rote.training import predict_to_file

    path = Path(path)
    if path.is_file():
        return load_detections(path)
    model = load_model(model_path, map_location=device or "cpu", trust=trust)  # PointRCNN or PV-RCNN
    return predict_to_file(
        model, dataset, path, frame_ids=frame_ids, batch_size=batch_size, device=device, progress=progress
    )


def evaluate_to(dets, dataset, folder: EvalFolder, classes=None):
    """The AP by depth range (:func:`rote.eval.kitti.evaluate_by_range`) of
    `dets` against the labels of `dataset`, written to the folder's
    eval.json and eval.txt; returns the RangeResult. `classes`: by default
    those of EVAL_CLASSES that the labels of the scans have (Car if none)."""
    from rote.eval import annotations as eval_io
    from rote.eval.kitti import evaluate_by_range

    gt = eval_io.read_label_dir(dataset.data_dir / "label_2", [str(d["frame_id"]) for d in dets])
    if classes is None:
        labelled = {str(n) for a in gt for n in a["name"]}
        classes = sorted(labelled & set(EVAL_CLASSES), key=EVAL_CLASSES.index) or ["Car"]
    result = evaluate_by_range(gt, dets, classes)
    atomic_write_text(folder.eval_json, json.dumps(result.to_dict(), indent=1))
    atomic_write_text(folder.eval_txt, result.table(recall_points=(40,)) + "\n")
    return result


def predict_and_evaluate(
    model_path, dataset, folder: EvalFolder, *, classes=None, device=None, progress=True, batch_size=4, trust=False
):
    """:func:`predict_once` into the folder's val_result.pkl, then
    :func:`evaluate_to` the folder: the RangeResult. Under torchrun rank 0
    evaluates; the other ranks get None."""
    from rote.training import distributed

    dets = predict_once(
        model_path, dataset, folder.val_result, device=device, progress=progress, batch_size=batch_size, trust=trust
    )
    if not distributed.current_world().is_main:
        return None
    return evaluate_to(dets, dataset, folder, classes)


def _ap_fields(result) -> dict:
    """A round record's AP fields: the text table and AP_BEV (R40, strict)
    by class and depth range; none without a result (another rank)."""
    if result is None:
        return {}
    summary = {
        c: {r: result.ap("bev", c, r, recall_points=40, overlap="strict") for r in RANGES} for c in result.classes
    }
    return {"table": result.table(recall_points=(40,)), "ap_bev_r40_strict": summary}


# --------------------------------------------------------------------------- the loop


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


@dataclass(frozen=True)
class _Loop:
    """What the rounds of one :func:`adapt` call read: its arguments, checked,
    and what they resolve to."""

    run: AdaptRun
    source_ckpt: Path
    target: object  # the target folder as given
    train_split: str
    val_split: str
    train_set: object  # the KittiDataset of train_split
    val_set: object  # and of val_split
    detector: str
    method: str
    fbf: bool
    pof: bool
    use_fbs: bool
    rounds: int
    continue_weights: bool
    epochs_per_round: int
    beta: float
    percentile: float
    threshold: float
    score_threshold: float
    max_scans: int | None
    device: object
    progress: bool
    batch_size: int
    source_counts: dict | None
    source_scenes: int | None
    lr: float | None
    trust: bool
    eval_rounds: str

    @property
    def train_ids(self) -> list:
        """The target train scans that the rounds use (the first max_scans)."""
        ids = self.train_set.frame_ids
        return ids[: self.max_scans] if self.max_scans else list(ids)

    def settings(self) -> dict:
        """adapt.json: what a rerun in the same folder must match."""
        settings = _settings(
            source_ckpt=self.source_ckpt.resolve(),
            target=Path(self.target).resolve(),
            detector=self.detector,
            method=self.method,
            fbf=bool(self.fbf),
            pof=bool(self.pof),
            fbs=self.use_fbs,
            continue_weights=bool(self.continue_weights),
            epochs_per_round=int(self.epochs_per_round),
            train_split=self.train_split,
            val_split=self.val_split,
            beta=self.beta,
            percentile=self.percentile,
            threshold=self.threshold,
            score_threshold=self.score_threshold,
            max_scans=self.max_scans,
        )
        if self.lr is not None:
            settings["lr"] = self.lr
        if self.eval_rounds != "all":  # absent when "all": runs from before the option resume
            settings["eval_rounds"] = self.eval_rounds
        if self.source_counts is not None or self.source_scenes is not None:
            settings.update(source_counts=dict(self.source_counts or {}), source_scenes=self.source_scenes)
        return settings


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
    from rote.training import distributed

    lr = _check_options(method, rounds, lr, eval_rounds)
    loop = _Loop(
        **_resolve(source_ckpt, target, train_split, val_split, method, fbf, fbs, detector, trust_checkpoint),
        run=AdaptRun(out),
        train_split=train_split,
        val_split=val_split,
        method=method,
        fbf=fbf,
        pof=pof,
        rounds=rounds,
        continue_weights=continue_weights,
        epochs_per_round=epochs_per_round,
        beta=beta,
        percentile=percentile,
        threshold=threshold,
        score_threshold=score_threshold,
        max_scans=max_scans,
        device=device,
        progress=progress,
        batch_size=batch_size,
        source_counts=source_counts,
        source_scenes=source_scenes,
        lr=lr,
        trust=trust_checkpoint,
        eval_rounds=eval_rounds,
    )
    _keep_settings(loop.run, loop.settings())
    world, _ = distributed.start(device)  # under torchrun: rank 0 writes, all ranks predict and train
    loop = dataclasses.replace(loop, progress=progress and world.is_main)
    records = [_round_zero(loop, world)]
    for r in range(1, rounds + 1):
        records.append(_round(loop, r, Path(records[-1]["model"]), world))
    if world.is_main:
        try:
            plot_rounds(records, loop.run.plot, title=f"{method} on {Path(target).name}")
        except Exception as exc:
            print(f"(no plot: {exc})")
    return records


def _check_options(method, rounds, lr, eval_rounds):
    """A clear error before any work; returns `lr` as a number (or None)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise ValueError(f"rounds must be a positive integer, got {rounds!r}")
    if lr is not None:
        lr = as_positive_number(lr, "lr")
    if eval_rounds not in ("all", "last"):
        raise ValueError(f"eval_rounds must be 'all' or 'last', got {eval_rounds!r}")
    return lr


def _resolve(source_ckpt, target, train_split, val_split, method, fbf, fbs, detector, trust) -> dict:
    """The detector of the source checkpoint, the target's splits and whether
    FB-S is on, with a clear error for what does not fit."""
    from rote.data import KittiDataset
    from rote.models.detectors import load_checkpoint, resolve_detector

    source_ckpt = Path(source_ckpt)
    # Read now: a clear error before any work, and the detector it holds.
    det = resolve_detector(detector, ckpt=load_checkpoint(source_ckpt, trust=trust))
    if fbs and not det.has_fbs:
        raise ValueError(
            f"FB-S needs PointRCNN's point classification stage; {det.label()} has none "
            "(rote-da adapts it with PO-F and FB-F only: leave FB-S out)"
        )
    use_fbs = method == "rote-da" and (det.has_fbs if fbs is None else bool(fbs))
    tgt = KittiDataset(target, train_split)
    val = KittiDataset(target, val_split)
    val.check(("velodyne", "calib", "label_2"))
    if method == "rote-da" and (fbf or use_fbs) and not tgt.has("ppscore"):
        raise FileNotFoundError(
            f"{tgt.data_dir / 'ppscore'} not found: rote-da needs the target's PP-scores "
            f"(run `rote ppscore {target}` first, or turn FB-F and FB-S off)"
        )
    return {
        "source_ckpt": source_ckpt,
        "target": target,
        "train_set": tgt,
        "val_set": val,
        "detector": det.name,
        "use_fbs": use_fbs,
    }


def _keep_settings(run: AdaptRun, settings: dict) -> None:
    """adapt.json: written by the first run; a rerun must have the same settings."""
    run.folder.mkdir(parents=True, exist_ok=True)
    if run.settings.is_file():
        old = json.loads(run.settings.read_text())
        old.setdefault("detector", "pointrcnn")  # runs from before PV-RCNN could be adapted
        if old != settings:
            diff = sorted(k for k in settings if old.get(k) != settings[k])
            raise ValueError(
                f"{run.folder} holds an adaptation run with other settings ({', '.join(diff)}); use another --out"
            )
    else:
        atomic_write_text(run.settings, json.dumps(settings, indent=1))


def _round_zero(loop: _Loop, world) -> dict:
    """Round 0: the source model on the target val scans."""
    from rote.training import distributed

    rnd = loop.run.round(0)
    rnd.folder.mkdir(exist_ok=True)
    if not rnd.done.is_file():
        result = predict_and_evaluate(
            loop.source_ckpt,
            loop.val_set,
            rnd,
            device=loop.device,
            progress=loop.progress,
            batch_size=loop.batch_size,
            trust=loop.trust,
        )
        if world.is_main:
            rec = {"round": 0, "model": str(loop.source_ckpt), **_ap_fields(result), "time": time.time()}
            atomic_write_text(rnd.done, json.dumps(rec, indent=1))
            _log(loop.run, rec)
    distributed.barrier()
    rec = rnd.record()
    if loop.progress:
        print(f"round 0 (source model):\n{rec['table']}")
    return rec


def _round(loop: _Loop, r: int, prev: Path, world) -> dict:
    """Round `r` from the model `prev` of the round before (a finished round
    is read back; an unfinished one resumes from its finished steps):
    detections, pseudo-labels, fine-tuning, evaluation."""
    from rote.training import distributed

    rnd = loop.run.round(r)
    if rnd.done.is_file():
        return rnd.record()
    rnd.folder.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    dets = predict_once(
        prev,
        loop.train_set,
        rnd.detections,
        frame_ids=loop.train_ids,
        device=loop.device,
        progress=loop.progress,
        batch_size=loop.batch_size,
        trust=loop.trust,
    )
    pseudo = _pseudo_labels(loop, rnd, dets, world)
    model_path = _fine_tune(loop, rnd, pseudo, prev)
    result = None
    if loop.eval_rounds == "all" or r == loop.rounds:
        result = predict_and_evaluate(
            model_path, loop.val_set, rnd, device=loop.device, progress=loop.progress, batch_size=loop.batch_size
        )
    ev = _ap_fields(result)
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
        atomic_write_text(rnd.done, json.dumps(rec, indent=1))
        _log(loop.run, rec)
    distributed.barrier()
    rec = rec if world.is_main else rnd.record()
    if loop.progress:
        print(f"round {r}: {n_pseudo} pseudo-labels\n{ev.get('table', '(not evaluated)')}")
    return rec


def _pseudo_labels(loop: _Loop, rnd: AdaptRound, dets, world) -> list:
    """The round's pseudo-labels: read back where a run left them, else made
    by rank 0 while the other ranks wait."""
    from rote.data.detections import load_detections, save_detections
    from rote.training import distributed

    pseudo = None
    if rnd.pseudo.is_file():
        pseudo = load_detections(rnd.pseudo)
    elif world.is_main:
        pseudo, report = _make_pseudo_labels(loop, rnd, dets)
        save_detections(pseudo, rnd.pseudo)
        atomic_write_text(rnd.refine_report, report + "\n")
    distributed.barrier()
    if pseudo is None:  # another rank: rank 0's pseudo-labels
        pseudo = load_detections(rnd.pseudo)
    return pseudo


def _make_pseudo_labels(loop: _Loop, rnd: AdaptRound, dets) -> tuple[list, str]:
    """The pseudo-labels of the loop's method from the round's detections,
    and the refinement report (Rote-DA's; empty for the others)."""
    if loop.method == "rote-da":
        from rote.method.refine import refine

        refined = refine(
            dets,
            loop.train_set,
            fbf=loop.fbf,
            pof=loop.pof,
            beta=loop.beta,
            percentile=loop.percentile,
            threshold=loop.threshold,
            source_counts=loop.source_counts,
            source_scenes=loop.source_scenes,
            progress=loop.progress,
        )
        report = str(refined.report)
        save_decisions(refined.decisions, rnd.filters)
        return list(refined), report
    if loop.method == "vanilla":
        from rote.method.baselines import vanilla_pseudo_labels

        return vanilla_pseudo_labels(dets, loop.score_threshold), ""
    return _st3d_round(loop.run, rnd.number), ""


def _fine_tune(loop: _Loop, rnd: AdaptRound, pseudo: list, prev: Path) -> Path:
    """Fine-tune on the pseudo-labels (from the source model, or from `prev`
    with ``continue_weights``); the model's path."""
    from rote.training import train

    labels = _labels_dict(pseudo)
    # FB-S reads the PP-scores of the scan.
    ids = [f for f in loop.train_ids if f in labels and (not loop.use_fbs or _has_ppscore(loop.train_set, f))]
    if not ids:
        raise ValueError(f"round {rnd.number}: no target scan has pseudo-labels")
    return train(
        None,
        loop.target,
        rnd.train,
        split=loop.train_split,
        labels=labels,
        init=prev if loop.continue_weights else loop.source_ckpt,
        use_ppscore=loop.use_fbs,
        epochs=loop.epochs_per_round,
        device=loop.device,
        progress=loop.progress,
        frame_ids=ids,
        detector=loop.detector,
        lr=loop.lr,
        trust_checkpoint=loop.trust,
    )


def _has_ppscore(dataset, frame_id) -> bool:
    return dataset.path("ppscore", frame_id).is_file()


def _st3d_round(run: AdaptRun, r: int) -> list:
    """ST3D's pseudo-labels of round r: the memory bank after the detections
    of rounds 1..r (replayed from their detections.pkl, so a resumed run
    rebuilds the same bank without storing it)."""
    from rote.data.detections import load_detections
    from rote.method.baselines import ST3DMemoryBank

    bank = ST3DMemoryBank()
    pseudo = []
    for k in range(1, r + 1):
        pseudo = bank.update(load_detections(run.round(k).detections))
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


def _log(run: AdaptRun, rec: dict) -> None:
    line = {k: v for k, v in rec.items() if k != "table"}
    with open(run.log, "a", encoding="utf-8") as f:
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
