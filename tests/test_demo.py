"""`rote demo` in a shortened form: tiny worlds, a tiny detector, 1 epoch,
1 self-training round on 4 target scans. Checks the report (every table,
numbers in range, figures), that a second run recomputes nothing, that a
changed setting recomputes only the stages that depend on it, resume of an
interrupted stage, and the input errors."""

import json
import re

import pytest
from test_models import tiny_config

from rote.apps.cli import main
from rote.apps.demo import ADAPT_RUNS, demo_settings, model_config, run_demo, stage_keys, stages_of

WORLD = {"traversals": 2, "route_length": 100.0, "azimuth_steps": 500, "val_fraction": 0.3, "split_gap": 20.0}


def tiny_settings(**kw):
    cfg = tiny_config()
    cfg["train"].update(batch_size=2)
    cfg["model"]["post"]["score_thresh"] = 0.0  # an untrained model: keep its boxes so that the loop has some
    base = dict(
        source={"preset": "kitti-like", **WORLD, "split": "trainval"},
        target={"preset": "lyft-like", **WORLD, "traversals": 3},
        source_val={"preset": "kitti-like", **WORLD},
        config=cfg,
        source_epochs=1,
        in_domain_epochs=1,
        sn_epochs=1,
        rounds=1,
        max_target_scans=4,
        max_source_scans=6,
        runs=list(ADAPT_RUNS),
    )  # the ablation too (off in small by default), so that Table 3 is checked
    base.update(kw)
    return demo_settings("small", **base)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    res = run_demo(out, tiny_settings(), progress=False)
    return out, res


def _table(md: str, title: str) -> list:
    """The data rows (cells) of the first markdown table after `title`."""
    lines = md.split(title, 1)[1].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return rows[2:]  # after the header and the separator


def test_report_has_every_table_with_numbers_in_range(demo):
    out, res = demo
    assert all(r["status"] == "ran" for r in res["stages"].values())
    assert set(res["stages"]) == {s.name for s in stages_of(tiny_settings())}
    md = (out / "report.md").read_text()
    for title in ("### AP_BEV, strict IoU", "### AP_3D, strict IoU", "### AP_BEV, loose IoU", "### AP_3D, loose IoU"):
        rows = _table(md, title)
        assert [r[0] for r in rows] == ["No Adaptation", "In Domain", "SN", "Vanilla ST", "ST3D", "Rote-DA"]
        for r in rows:
            vals = [float(v) for v in r[1:]]
            assert len(vals) == 12 and all(0 <= v <= 100 for v in vals)
    assert "1 self-training rounds of 1 epoch(s), maximum learning rate 0.0001;" in md  # small's self_training_lr
    abl = _table(md, "## Table 3: ablation")
    assert [r[:3] for r in abl[:6]] == [
        ["", "", ""],
        ["x", "", ""],
        ["", "x", "x"],
        ["x", "", "x"],
        ["x", "x", ""],
        ["x", "x", "x"],
    ]
    assert abl[6][0] == "No Adaptation" and all(0 <= float(v) <= 100 for r in abl for v in r[3:] if v)
    # Table 1's Rote-DA row is the last round of the rote-da stage, its No Adaptation row the source model.
    rep = json.loads((out / "report.json").read_text())
    last = json.loads(next((out / "cache").glob("adapt-rote-da-*/run/round_01/eval.json")).read_text())
    assert rep["evals"]["adapt-rote-da"] == last
    rote_row = _table(md, "### AP_BEV, strict IoU")[-1]
    assert float(rote_row[4]) == pytest.approx(last["ap"]["R40"]["strict"]["bev"]["Car"]["0-80"], abs=0.051)
    targets = _table(md, "## The targets")
    assert [r[0] for r in targets] == ["Car", "Pedestrian", "Cyclist"] and all(r[4] in ("yes", "no") for r in targets)
    for k in rep["targets"]:
        for vs, other in (("vs_no_adaptation", "no_adaptation"), ("vs_vanilla", "vanilla")):
            d = k[vs]  # the bootstrap's point estimate is the table's AP
            assert d["a"] == pytest.approx(k["rote_da"]) and d["b"] == pytest.approx(k[other])
            assert d["low"] <= d["high"] and 0 <= d["p_a_better"] <= 1
    # Objects (each labelled in every scan that sees it) are fewer than boxes.
    assert "Ground truth in target val (0-80 m): Car " in md
    for c in ("Car", "Pedestrian", "Cyclist"):
        assert rep["val_objects"][c]["boxes"] == rep["evals"]["no_adaptation"]["num_gt"][c]["0-80"]
        assert 0 <= rep["val_objects"][c]["objects"] <= rep["val_objects"][c]["boxes"]
    # The domain gap: the source model on a held-out world of its own domain against No Adaptation.
    gap = _table(md, "## The domain gap per class")
    assert [r[0].split(" (")[0].split(",")[0] for r in gap] == [
        "Source model",
        "No Adaptation",
        "In Domain",
        "Gap: held-out source world minus No Adaptation",
    ]
    for i, c in enumerate(("Car", "Pedestrian", "Cyclist"), 1):
        home, away = (float(gap[r][i].split(" (")[0]) for r in (0, 1))
        assert float(gap[3][i]) == pytest.approx(home - away, abs=0.11)
        assert (
            rep["domain_gap"][c]["source_val"]["strict"]
            == rep["evals"]["source_val"]["ap"]["R40"]["strict"]["bev"][c]["0-80"]
        )
        assert rep["domain_gap"][c]["no_adaptation"]["strict"] == pytest.approx(float(targets[i - 1][2]), abs=0.051)
    assert set(rep["source_val_objects"]) == {"Car", "Pedestrian", "Cyclist"}
    # The share of the gap each method closes, from the same AP.
    ap = {st: rep["evals"][st]["ap"]["R40"]["strict"]["bev"] for st in ("no_adaptation", "in_domain", "adapt-rote-da")}
    for c in ("Car", "Pedestrian", "Cyclist"):
        gap_c = ap["in_domain"][c]["0-80"] - ap["no_adaptation"][c]["0-80"]
        want = None if gap_c <= 0 else 100 * (ap["adapt-rote-da"][c]["0-80"] - ap["no_adaptation"][c]["0-80"]) / gap_c
        assert rep["gap_closed"]["adapt-rote-da"][c] == (None if want is None else pytest.approx(want))
    assert "### The share of the No Adaptation to In Domain gap closed" in md
    # The size diagnostic of four models, with every class's cells.
    assert set(rep["sizes"]) == {"source_val", "no_adaptation", "in_domain", "adapt-rote-da"}
    for summary in rep["sizes"].values():
        assert set(summary) == {"Car", "Pedestrian", "Cyclist"} and "0-30" in summary["Car"]
    assert "## Box sizes: measured or a prior?" in md and "| Car | 0-80 |" in md
    # The filter picture shows the run's own round-1 decisions.
    assert list((out / "cache").glob("adapt-rote-da-*/run/round_01/filters.npz"))
    auroc = _table(md, "## PP-score quality")
    assert auroc[0][0] == "mobile objects (all)" and 0.5 < float(auroc[0][1]) <= 1
    pl = _table(md, "## Pseudo-label precision and recall per round")
    assert len(pl) == len(ADAPT_RUNS)  # one round per run
    for r in pl:
        for cell in r[2:]:
            p, rec = re.match(r"(\S+) / (\S+) \(\d+\)", cell).groups()
            assert all(v == "-" or 0 <= float(v) <= 100 for v in (p, rec))
    times = _table(md, "## Time per stage")
    assert len(times) == len(res["stages"]) + 1 and all(float(r[2]) >= 0 and float(r[3]) >= 0 for r in times)
    assert "| torch |" in md and "| cores |" in md
    for png in ("rounds", "pr_curves", "bev_detections", "bev_filters", "stage_times"):
        assert (out / "figures" / f"{png}.png").stat().st_size > 5000
        assert f"figures/{png}.png" in md


def test_second_run_reuses_everything(demo, capsys):
    out, _ = demo
    stamps = {p: p.stat().st_mtime_ns for p in (out / "cache").glob("*/stage.json")}
    res = run_demo(out, tiny_settings(), progress=False)
    assert all(r["status"] == "reused" for r in res["stages"].values())
    assert {p: p.stat().st_mtime_ns for p in (out / "cache").glob("*/stage.json")} == stamps
    assert "Table 1" in capsys.readouterr().out  # the tables are printed again


def test_changed_setting_recomputes_only_dependents(demo):
    out, _ = demo
    base = stage_keys(stages_of(tiny_settings()))
    # A PP-score setting changes the PP-scores and every self-training run (and
    # the size diagnostic, which reads Rote-DA's last round), nothing else.
    changed = stage_keys(stages_of(tiny_settings(ppscore={"mode": "map", "radius": 0.4})))
    assert {n for n in base if base[n] != changed[n]} == {"ppscore", "size"} | {f"adapt-{r}" for r in ADAPT_RUNS}
    # The self-training learning rate: the PointRCNN self-training runs only.
    changed = stage_keys(stages_of(tiny_settings(self_training_lr=3e-4)))
    assert {n for n in base if base[n] != changed[n]} == {"size"} | {f"adapt-{r}" for r in ADAPT_RUNS}
    # The held-out source-domain world: that stage and the size diagnostic.
    changed = stage_keys(stages_of(tiny_settings(source_val={"preset": "kitti-like", **WORLD, "traversals": 3})))
    assert {n for n in base if base[n] != changed[n]} == {"source_val", "size"}
    changed = stage_keys(stages_of(tiny_settings(seed=1)))
    assert all(base[n] != changed[n] for n in base)
    # Run one: SN's epochs.
    res = run_demo(out, tiny_settings(sn_epochs=2), progress=False)
    ran = {n for n, r in res["stages"].items() if r["status"] == "ran"}
    assert ran == {"sn"}
    # Back to the first settings: everything is still there.
    res = run_demo(out, tiny_settings(), progress=False)
    assert all(r["status"] == "reused" for r in res["stages"].values())


def test_world_preset_contents_are_part_of_the_keys(monkeypatch):
    import dataclasses

    from rote.sim import presets

    base = stage_keys(stages_of(tiny_settings()))
    kitti = presets.WORLD_PRESETS["kitti-like"]
    monkeypatch.setitem(
        presets.WORLD_PRESETS,
        "kitti-like",
        dataclasses.replace(kitti, car=dataclasses.replace(kitti.car, std=(0.5, 0.2, 0.2))),
    )
    changed = stage_keys(stages_of(tiny_settings()))
    assert base["source"] != changed["source"] and base["target"] == changed["target"]
    assert base["source_model"] != changed["source_model"]


def test_in_domain_starts_from_the_source_model_or_from_scratch():
    by_name = {st.name: st for st in stages_of(tiny_settings())}
    assert "source_model" in by_name["in_domain"].deps  # small: fine-tuned from the source model
    by_name = {st.name: st for st in stages_of(tiny_settings(in_domain_init="scratch"))}
    assert by_name["in_domain"].deps == ("target",)
    assert demo_settings("full")["in_domain_init"] == "scratch"
    with pytest.raises(ValueError, match="in_domain_init"):
        tiny_settings(in_domain_init="imagenet")


def test_ablation_rows_are_opt_in_for_small(capsys):
    import argparse

    from rote.apps.commands.demo_cmd import register, settings_of
    from rote.apps.demo import MAIN_RUNS

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def runs(*argv):
        return settings_of(parser.parse_args(["demo", *argv]))["runs"]

    assert runs() == list(MAIN_RUNS) and runs("--preset", "full") == list(ADAPT_RUNS)
    assert runs("--ablation") == list(ADAPT_RUNS)
    assert runs("--preset", "full", "--no-ablation") == runs("--preset", "full", "--skip-ablation") == list(MAIN_RUNS)
    # The ablation runs evaluate their last round only; the main runs every round.
    stages = {st.name: st for st in stages_of(tiny_settings(rounds=2))}
    assert stages["adapt-pof"].settings["eval_rounds"] == "last"
    assert "eval_rounds" not in stages["adapt-rote-da"].settings


def test_interrupted_stage_resumes_from_its_finished_parts(demo):
    out, _ = demo
    folder = next((out / "cache").glob("adapt-pof-*"))
    model = folder / "run" / "round_01" / "train" / "model.pt"
    mtime = model.stat().st_mtime_ns
    (folder / "stage.json").unlink()  # as if killed after training, before the stage was marked done
    (folder / "run" / "round_01" / "round.json").unlink()
    res = run_demo(out, tiny_settings(), progress=False)
    assert {n for n, r in res["stages"].items() if r["status"] == "ran"} == {"adapt-pof"}
    assert model.stat().st_mtime_ns == mtime and (folder / "stage.json").is_file()


def test_only_some_stages(tmp_path):
    res = run_demo(tmp_path / "o", tiny_settings(), only=["ppscore"], progress=False)
    assert set(res["stages"]) == {"target", "ppscore"} and res["report"] is None
    assert not (tmp_path / "o" / "report.md").exists()


def test_bad_input(tmp_path, capsys):
    with pytest.raises(ValueError, match="unknown demo preset"):
        demo_settings("medium")
    with pytest.raises(ValueError, match="rounds must be a positive integer"):
        tiny_settings(rounds=0)
    for bad in (0, -1e-4, float("nan"), "fast"):
        with pytest.raises(ValueError, match="self_training_lr must be a positive number"):
            tiny_settings(self_training_lr=bad)
    assert demo_settings("full")["self_training_lr"] is None  # the paper's, from the config
    with pytest.raises(ValueError, match="unknown self-training run"):
        tiny_settings(runs=["rote-da", "magic"])
    with pytest.raises(ValueError, match="unknown stage"):
        run_demo(tmp_path / "o", tiny_settings(), only=["nope"], progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        run_demo(tmp_path / "file", tiny_settings(), progress=False)
    assert main(["demo", "--out", str(tmp_path / "o"), "--rounds", "0"]) == 2
    assert "rounds must be a positive integer" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "o"), "--stages", "source,bogus"]) == 2
    assert "unknown stage 'bogus'" in capsys.readouterr().err


def test_report_without_the_ablation(demo, tmp_path):
    from rote.apps.demo import ABLATION_RUNS, MAIN_RUNS
    from rote.apps.report import write_report

    out, res = demo
    skip = {f"adapt-{r}" for r in ABLATION_RUNS}
    records = {n: r for n, r in res["stages"].items() if n not in skip}
    folders = {n: out / "cache" / r["folder"] for n, r in records.items()}
    write_report(tmp_path, tiny_settings(runs=list(MAIN_RUNS)), folders, records, echo=False)
    md = (tmp_path / "report.md").read_text()
    assert "(not run: the demo ran without the ablation)" in md
    assert [r[0] for r in _table(md, "### AP_BEV, strict IoU")][-1] == "Rote-DA"
    assert len(_table(md, "## Pseudo-label precision and recall per round")) == len(MAIN_RUNS)
    assert (tmp_path / "figures" / "pr_curves.png").stat().st_size > 5000


def test_pvrcnn_rows(demo, tmp_path):
    """With pvrcnn_runs the demo adds PV-RCNN's source model, No Adaptation
    and self-training (rote-da = PO-F + FB-F, no FB-S) and the report gains
    their rows; the PointRCNN stages are reused."""
    import shutil

    from test_pvrcnn_train import tiny_config as tiny_pvrcnn_config

    out = tmp_path / "out"
    shutil.copytree(demo[0], out, symlinks=True)
    settings = tiny_settings(pvrcnn_runs=["rote-da", "vanilla"], pvrcnn_config=tiny_pvrcnn_config(), pvrcnn_epochs=1)
    res = run_demo(out, settings, progress=False)
    ran = {n for n, r in res["stages"].items() if r["status"] == "ran"}
    assert ran == {"pvrcnn_source_model", "pvrcnn_no_adaptation", "pvrcnn_adapt-rote-da", "pvrcnn_adapt-vanilla"}
    adapt_json = json.loads(
        (out / "cache" / res["stages"]["pvrcnn_adapt-rote-da"]["folder"] / "run" / "adapt.json").read_text()
    )
    assert adapt_json["fbs"] is False and adapt_json["pof"] and adapt_json["fbf"]
    md = (out / "report.md").read_text()
    rows = _table(md, "### AP_BEV, strict IoU")
    assert [r[0] for r in rows][-3:] == ["PV-RCNN No Adaptation", "PV-RCNN Vanilla ST", "PV-RCNN Rote-DA (PO-F + FB-F)"]
    for r in rows[-3:]:
        assert all(0 <= float(v) <= 100 for v in r[1:])
    pv = _table(md, "PV-RCNN (Rote-DA = PO-F + FB-F):")
    assert [r[0] for r in pv] == ["Car", "Pedestrian", "Cyclist"]
    rep = json.loads((out / "report.json").read_text())
    assert [k["class"] for k in rep["targets_pvrcnn"]] == ["Car", "Pedestrian", "Cyclist"]
    with pytest.raises(ValueError, match="unknown PV-RCNN self-training run"):
        tiny_settings(pvrcnn_runs=["rote-da", "pof_fbs"])
    with pytest.raises(ValueError, match="pvrcnn_runs must include rote-da"):
        tiny_settings(pvrcnn_runs=["vanilla"])


def test_git_commit_only_of_a_rote_checkout(tmp_path):
    import subprocess

    from rote.apps.report import git_commit

    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    for d in ("rote", "lib/site-packages/rote"):
        (tmp_path / d).mkdir(parents=True)
        (tmp_path / d / "__init__.py").write_text("")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    assert git_commit((tmp_path / "rote").resolve())  # the checkout's own package
    assert git_commit((tmp_path / "lib" / "site-packages" / "rote").resolve()) is None  # installed elsewhere


def test_presets_are_yaml_files_and_a_file_of_ones_own_builds_on_them(tmp_path):
    from rote.apps.demo import DEMO_PRESETS, read_preset
    from rote.models.config import CONFIG_DIR, read_yaml

    full, small = read_preset("full"), read_preset("small")
    assert set(full) == set(small) and "preset" not in full
    own = read_yaml(CONFIG_DIR / DEMO_PRESETS["small"])
    assert own.pop("base") == "full"
    for key in full:  # small is full with its own file's keys over it, mappings key by key
        want = {**full[key], **own[key]} if isinstance(full[key], dict) and key in own else own.get(key, full[key])
        assert small[key] == want, key
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "mine.yaml").write_text("base: small\ntrain: {epochs: 2}\n")
    (tmp_path / "mine.yaml").write_text(
        "base: small\ntarget: {route_length: 600.0}\nrounds: 3\nconfig: cfg/mine.yaml\nruns: [rote-da]\n"
    )
    s = demo_settings(tmp_path / "mine.yaml")
    assert s["rounds"] == 3 and s["runs"] == ["rote-da"] and s["preset"] == str(tmp_path / "mine.yaml")
    assert s["target"] == {**small["target"], "route_length": 600.0}
    assert s["config"] == str(tmp_path / "cfg" / "mine.yaml")  # relative to the preset file
    assert model_config(s)["train"]["epochs"] == 2
    # Its stages are small's but those that read what it changed.
    keys, small_keys = (stage_keys(stages_of(x)) for x in (s, demo_settings("small")))
    assert keys["source"] == small_keys["source"] and keys["target"] != small_keys["target"]


@pytest.mark.parametrize(
    "text, error",
    [
        ("base: small\nround: 3\n", "unknown demo setting round"),
        ("base: small\ntarget: {route_lenght: 600.0}\n", "unknown key target.route_lenght"),
        ("base: small\nppscore: {mode: map, radious: 0.3}\n", "unknown key ppscore.radious"),
        ("base: small\nsource: lyft-like\n", "source must be a mapping"),
        ("seed: 0\nrounds: 3\n", "missing demo setting"),
        ("base: medium\n", "is not a built-in config or a file"),
        ("base: small\nrounds: 0\n", "rounds must be a positive integer"),
        ("base: small\ntarget: {preset: waymo-like}\n", "waymo-like"),
        ("base: small\ntarget: {route_length: 1000000000000000000000000000000}\n", "route_length must be at most"),
        ("base: small\ntarget: {route_length: '500'}\n", "target.route_length must be a number"),
        ("base: small\nruns: [rote-da, {a: 1}]\n", "runs must be a list of run names"),
        ("base: small\nppscore: {mode: nearest}\n", "ppscore.mode must be"),
        ("base: small\nconfig: nope.yaml\n", "config file not found"),
        ("base: small\nconfig_overrides: {train: {lrr: 1}}\n", "unknown key train.lrr"),
        ("base: small\n[", "not valid YAML"),
    ],
)
def test_a_bad_preset_file_names_itself_and_the_key(tmp_path, text, error):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises((ValueError, FileNotFoundError), match=error) as exc:
        demo_settings(path)
    assert "bad.yaml" in str(exc.value)


def test_the_old_presets_name_still_works_with_a_warning():
    import rote.apps.demo as demo

    with pytest.warns(DeprecationWarning, match="PRESETS is deprecated"):
        old = demo.PRESETS
    assert old["small"] == demo.read_preset("small") and set(old) == set(demo.DEMO_PRESETS)
