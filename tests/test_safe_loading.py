"""No code from data files (issue #20): every pickle rote reads goes through
rote.utils.safe_pickle, which admits plain data and numpy arrays only, and
checkpoints load with torch.load(weights_only=True) unless trusted."""

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch
from test_models import tiny_config

from rote.apps.cli import main
from rote.data.detections import check_detections, load_detections, save_detections
from rote.eval import annotations as eval_io
from rote.models import PointRCNN, load_checkpoint, load_model
from rote.models.pointrcnn import read_checkpoint
from rote.training import GTDatabase
from rote.training.trainer import save_checkpoint
from rote.utils import safe_pickle
from rote.utils.safe_pickle import UnsafeCheckpointError, UnsafePickleError, load_checkpoint_file, load_pickle, loads

SYSTEM = f"{os.system.__module__}.system"  # posix.system on Linux


class _Shell:
    """Unpickling this runs a shell command (writes the marker file)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch '{self.marker}'",)


class _Eval:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return eval, (f"__import__('pathlib').Path({self.marker!r}).touch()",)


class _Custom:
    """A plain user class (no code in its pickle beyond naming the class)."""

    def __init__(self, value=3):
        self.value = value


def _scan(fid, n, rng, **extra):
    return {
        "frame_id": fid,
        "name": np.array(["Car", "Pedestrian", "Cyclist"])[rng.integers(0, 3, n)],
        "score": rng.random(n).astype(np.float32),
        "boxes_lidar": rng.random((n, 7)),
        "truncated": np.zeros(n),
        "occluded": np.zeros(n, np.int64),
        "alpha": rng.random(n),
        "bbox": rng.random((n, 4)),
        "dimensions": rng.random((n, 3)) + 1,
        "location": rng.random((n, 3)),
        "rotation_y": rng.random(n),
        **extra,
    }


def _same(a, b):
    """Equal and of the same types all the way down (arrays: dtype, shape, values, writeability)."""
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.flags.writeable == b.flags.writeable
        assert a.flags.f_contiguous == b.flags.f_contiguous
        if a.dtype == object:
            for x, y in zip(a.ravel(), b.ravel()):
                _same(x, y)
        else:
            assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y)
    elif isinstance(a, float) and a != a:
        assert b != b
    else:
        assert a == b and (not isinstance(a, np.generic) or a.dtype == b.dtype)


def _evil_detections(marker, payload=_Shell):
    rng = np.random.default_rng(0)
    return [_scan("000000", 2, rng), _scan("000001", 1, rng, metadata={"note": payload(marker)})]


@pytest.fixture
def evil(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(_evil_detections(marker), protocol=4))
    yield path, marker
    assert not marker.exists(), "the pickle's command ran"


def _check_refusal(exc, path, global_name=SYSTEM):
    text = str(exc)
    assert isinstance(exc, ValueError) and str(path) in text and global_name in text, text


# --------------------------------------------------------------------------- refused by every loader


@pytest.mark.parametrize("payload,name", [(_Shell, SYSTEM), (_Eval, "builtins.eval")])
def test_a_pickle_that_runs_code_is_refused_unrun(tmp_path, payload, name):
    marker = tmp_path / "pwned"
    for proto in (0, 2, 4, 5):
        path = tmp_path / f"evil{proto}.pkl"
        path.write_bytes(pickle.dumps(_evil_detections(marker, payload), protocol=proto))
        g = name.replace("builtins", "__builtin__") if proto < 3 else name
        for load in (load_pickle, load_detections, eval_io.read_result_pkl, eval_io.read_annos):
            with pytest.raises(UnsafePickleError) as exc:
                load(path)
            _check_refusal(exc.value, path, g)
        with pytest.raises(UnsafePickleError) as exc:
            loads(path.read_bytes(), source="downloaded bytes")
        _check_refusal(exc.value, "downloaded bytes", g)
    assert not marker.exists()


def test_gt_database_load_refuses_code(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "gt_database.pkl"
    path.write_bytes(pickle.dumps({"entries": [{"name": "Car", "x": _Shell(marker)}], "with_ppscore": False}))
    with pytest.raises(UnsafePickleError) as exc:
        GTDatabase.load(path)
    _check_refusal(exc.value, path)
    assert not marker.exists()
    path.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(ValueError, match="not a rote ground-truth database"):
        GTDatabase.load(path)


def test_rote_eval_refuses_an_evil_result_pkl(evil, tmp_path, capsys):
    path, marker = evil
    (tmp_path / "label_2").mkdir()
    (tmp_path / "label_2" / "000000.txt").write_text("Car 0.00 0 -1.5 100 100 200 200 1.5 1.6 3.9 1.0 1.5 20.0 -1.5\n")
    assert main(["eval", "--gt", str(tmp_path / "label_2"), "--det", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and SYSTEM in err and "refused" in err
    # The command line in a fresh process, too: the rote the tests import
    # (the installed package, or PYTHONPATH's), not the source folder, which
    # has no compiled core in a fresh clone.
    run = subprocess.run(
        [sys.executable, "-m", "rote", "eval", "--gt", str(tmp_path / "label_2"), "--det", str(path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert run.returncode == 2 and str(path) in run.stderr and SYSTEM in run.stderr, run.stderr
    assert not marker.exists()


# --------------------------------------------------------------------------- plain data loads as before


def test_detection_pickles_load_as_before(tmp_path):
    rng = np.random.default_rng(1)
    dets = [
        _scan(
            "000003",
            3,
            rng,
            metadata={
                "k": np.int32(2),
                "t": (1, 2.5, None),
                "s": {"a", "b"},
                "c": 1 + 2j,
                "b": b"raw",
                "u": np.str_("x"),
                "f": np.float64(0.5),
                "ok": np.bool_(True),
                "nan": float("nan"),
            },
        ),
        _scan(7, 0, rng),
        _scan(12, 2, rng, pred_labels=np.array([1, 2], np.int64), image_shape=np.array([375, 1242], np.int32)),
    ]
    for proto in range(0, 6):
        path = tmp_path / f"dets{proto}.pkl"
        path.write_bytes(pickle.dumps(dets, protocol=proto))
        with open(path, "rb") as f:
            plain = pickle.load(f)
        _same(load_pickle(path), plain)
        _same(load_detections(path), check_detections(plain, str(path)))
        got = eval_io.read_result_pkl(path)
        assert [a["frame_id"] for a in got] == ["000003", "7", "12"]
        _same(got[0]["metadata"], plain[0]["metadata"])
    out = save_detections(dets, tmp_path / "saved.pkl")  # rote's own files
    _same(load_detections(out), load_detections(tmp_path / "dets4.pkl"))


@pytest.mark.parametrize("proto", range(0, 6))
def test_numpy_values_round_trip(proto):
    values = [
        np.arange(3.0),
        np.asfortranarray(np.ones((2, 3))),
        np.arange(6.0)[::2],
        np.array(["Car", "Van"]),
        np.array([b"ab", b"c"]),
        np.float32(1.5),
        np.int64(-3),
        np.uint8(7),
        np.str_("ab"),
        np.bool_(False),
        np.complex64(1 - 1j),
        np.array([{"a": 1}, None, np.zeros(2)], dtype=object),
        np.array(["2020-01-01"], dtype="M8[D]"),
        np.array([5], dtype="m8[s]"),
        np.zeros((0, 7)),
        np.arange(4, dtype=">i4"),
        np.array(3.0),
        np.dtype("f4"),
        np.dtype(">i2"),
        np.float16(2),
        {"nested": [np.zeros((2, 2), np.float32), (np.int16(1),)]},
        frozenset({1, 2}),
        bytearray(b"xy"),
    ]
    for v in values:
        data = pickle.dumps(v, protocol=proto)
        _same(loads(data), pickle.loads(data))


def test_gt_database_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    entries = [
        {
            "name": "Car",
            "box": rng.random(7),
            "points": rng.random((5, 4)).astype(np.float32),
            "ppscore": rng.random(5).astype(np.float32),
            "frame_id": "000001",
        },
        {
            "name": "Cyclist",
            "box": rng.random(7),
            "points": rng.random((2, 4)).astype(np.float32),
            "ppscore": None,
            "frame_id": "000002",
        },
    ]
    path = GTDatabase(entries, True).save(tmp_path / "gt_database.pkl")
    db = GTDatabase.load(path)
    assert db.with_ppscore is True and db.by_class == {"Car": [0], "Cyclist": [1]}
    _same(db.entries, entries)


# --------------------------------------------------------------------------- what numpy admits, checked


def _op_pickle(*parts) -> bytes:
    """A protocol-2 pickle from opcodes (strings are short BINUNICODE)."""
    out = [pickle.PROTO + b"\x02"]
    for p in parts:
        out.append(
            p if isinstance(p, bytes) else pickle.BINUNICODE + len(p.encode()).to_bytes(4, "little") + p.encode()
        )
    return b"".join(out + [pickle.STOP])


def G(module, name):
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def BYTES(b):
    return pickle.SHORT_BINBYTES + bytes([len(b)]) + b


TUPLE = pickle.TUPLE
MARK, REDUCE, BUILD, NONE = pickle.MARK, pickle.REDUCE, pickle.BUILD, pickle.NONE
FALSE, TRUE = pickle.NEWFALSE, pickle.NEWTRUE


def PUT(i):
    return pickle.BINPUT + bytes([i])


def GET(i):
    return pickle.BINGET + bytes([i])


def INT(i):
    return pickle.BININT1 + bytes([i])


def DTYPE(code):  # numpy.dtype(code, False, True), memo 0, state not yet set
    return [G("numpy", "dtype"), MARK, code, FALSE, TRUE, TUPLE, REDUCE, PUT(0)]


def test_numpy_is_admitted_through_checks_only():
    mod = "numpy._core" if np.__version__ >= "2" else "numpy.core"
    bad = {
        # numpy.ndarray called directly builds an object array over raw bytes (a crash, or worse)
        "a call of numpy.ndarray": _op_pickle(
            G("numpy", "ndarray"), MARK, MARK, INT(1), TUPLE, *DTYPE("O")[:-1], BYTES(b"\x41" * 8), TUPLE, REDUCE
        ),
        # a dtype whose state gives an object field and an int field the same bytes
        "structured numpy dtype": _op_pickle(
            *DTYPE("V8"),
            MARK,
            INT(3),
            "|",
            NONE,
            MARK,
            "a",
            "b",
            TUPLE,
            pickle.EMPTY_DICT,
            "a",
            MARK,
            *DTYPE("O")[:-1],
            INT(0),
            TUPLE,
            pickle.SETITEM,
            "b",
            MARK,
            *DTYPE("i8")[:-1],
            INT(0),
            TUPLE,
            pickle.SETITEM,
            INT(8),
            INT(1),
            INT(27),
            TUPLE,
            BUILD,
        ),
        # a dtype used by an array before its state is set (so that BUILD would change a dtype in use)
        "used before its state was set": _op_pickle(
            *DTYPE("f8"),
            G(f"{mod}.numeric", "_frombuffer"),
            MARK,
            BYTES(b"\0" * 8),
            GET(0),
            MARK,
            INT(1),
            TUPLE,
            "C",
            TUPLE,
            REDUCE,
        ),
        # BUILD on something that is not a fresh numpy array or dtype
        "a state for a dict": _op_pickle(pickle.EMPTY_DICT, pickle.EMPTY_DICT, BUILD),
        "_codecs.encode with 'rot13'": _op_pickle(G("_codecs", "encode"), MARK, "abc", "rot13", TUPLE, REDUCE),
        "_reconstruct of anything but a plain ndarray": _op_pickle(
            G(f"{mod}.multiarray", "_reconstruct"),
            MARK,
            G("builtins", "dict"),
            MARK,
            INT(0),
            TUPLE,
            BYTES(b"b"),
            TUPLE,
            REDUCE,
        ),
        "the pickle global builtins.getattr": _op_pickle(G("builtins", "getattr"), MARK, "x", "y", TUPLE, REDUCE),
        "the pickle global numpy.load": _op_pickle(G("numpy", "load"), MARK, "x", TUPLE, REDUCE),
        "the pickle global copyreg._reconstructor": _op_pickle(G("copyreg", "_reconstructor")),
    }
    for what, data in bad.items():
        with pytest.raises(UnsafePickleError, match="refused") as exc:
            loads(data, source="crafted.pkl")
        assert what in str(exc.value) and str(exc.value).startswith("crafted.pkl: "), (what, str(exc.value))
    # A dtype built twice: the second BUILD is refused.
    minus1 = pickle.BININT + (-1).to_bytes(4, "little", signed=True)
    state = [MARK, INT(3), ">", NONE, NONE, NONE, minus1, minus1, INT(0), TUPLE]  # big-endian
    once = _op_pickle(*DTYPE("f8"), *state, BUILD)
    assert loads(once) == np.dtype(">f8")
    twice = _op_pickle(*DTYPE("f8"), *state, BUILD, GET(0), *state, BUILD)
    with pytest.raises(UnsafePickleError, match="has just made gets one, once"):
        loads(twice)
    # numpy's shared dtypes stay as they were: the dtype a pickle asks for is always a new object.
    shared = _op_pickle(G("numpy", "dtype"), MARK, "f8", FALSE, FALSE, TUPLE, REDUCE, *state, BUILD)
    assert loads(shared) == np.dtype(">f8") and np.dtype("f8").byteorder == "="
    with pytest.raises(UnsafePickleError, match="structured numpy dtype"):
        loads(pickle.dumps(np.zeros(2, dtype=[("a", "f4"), ("b", "i8")])))
    with pytest.raises(ValueError, match="not a readable pickle"):
        loads(b"not a pickle")
    assert "numpy.ndarray" in safe_pickle.ADMITTED and "builtins.eval" not in safe_pickle.ADMITTED


# --------------------------------------------------------------------------- checkpoints


def _trainer_state(model):
    """What `rote train` writes after each epoch (rote/training/trainer.py)."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.95, 0.99), weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt,
        max_lr=1e-3,
        total_steps=4,
        pct_start=0.4,
        div_factor=10,
        base_momentum=0.85,
        max_momentum=0.95,
        cycle_momentum=True,
    )
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    sched.step()
    return {
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(),
        "epoch": 1,
        "config": model.config,
        "format": model.checkpoint_format,
    }


def test_rote_checkpoints_load_weights_only(tmp_path):
    model = PointRCNN(tiny_config())
    epoch = save_checkpoint(tmp_path / "epoch_001.pt", _trainer_state(model))
    final = save_checkpoint(tmp_path / "model.pt", model.checkpoint())
    for path in (final, epoch):
        torch.load(path, weights_only=True)  # what rote now does
        ckpt = read_checkpoint(path)
        assert ckpt["format"] == model.checkpoint_format
        loaded = load_model(path)
        assert all(torch.equal(loaded.state_dict()[k], model.state_dict()[k]) for k in model.state_dict())
    state = load_checkpoint_file(epoch)
    assert state["epoch"] == 1 and state["scheduler"]["_step_count"] == 2 and state["optimizer"]["state"]


def test_a_checkpoint_holding_objects_needs_trust(tmp_path):
    model = PointRCNN(tiny_config())
    path = save_checkpoint(tmp_path / "foreign.pt", {**model.checkpoint(), "extra": _Custom(5)})
    name = f"{_Custom.__module__}._Custom"
    for load in (read_checkpoint, load_checkpoint, load_model, PointRCNN.from_checkpoint, load_checkpoint_file):
        with pytest.raises(UnsafeCheckpointError) as exc:
            load(path)
        text = str(exc.value)
        assert str(path) in text and name in text and "--trust-checkpoint" in text and "trust=True" in text, text
    ckpt = read_checkpoint(path, trust=True)
    assert isinstance(ckpt["extra"], _Custom) and ckpt["extra"].value == 5
    assert isinstance(load_model(path, trust=True), PointRCNN)
    assert isinstance(PointRCNN.from_checkpoint(path, trust=True), PointRCNN)
    # A command in a checkpoint does not run either.
    marker = tmp_path / "pwned"
    shell = save_checkpoint(tmp_path / "shell.pt", {**model.checkpoint(), "extra": _Shell(marker)})
    with pytest.raises(UnsafeCheckpointError, match=SYSTEM):
        load_model(shell)
    assert not marker.exists()
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.pt"):
        read_checkpoint(tmp_path / "junk.pt")


def test_cli_trust_checkpoint(tmp_path, capsys):
    model = PointRCNN(tiny_config())
    path = save_checkpoint(tmp_path / "foreign.pt", {**model.checkpoint(), "extra": _Custom()})
    none = str(tmp_path / "no-dataset")
    commands = {
        "predict": [
            "predict",
            "--ckpt",
            str(path),
            "--dataset",
            none,
            "--out",
            str(tmp_path / "r.pkl"),
            "--no-progress",
        ],
        "adapt": ["adapt", "--source-ckpt", str(path), "--target", none, "--out", str(tmp_path / "a"), "--no-progress"],
    }
    for argv in commands.values():
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert str(path) in err and "--trust-checkpoint" in err, err
        # Trusted, the checkpoint loads and the command goes on (to the missing dataset).
        assert main(argv + ["--trust-checkpoint"]) == 2
        err = capsys.readouterr().err
        assert "refused" not in err and "no-dataset" in err, err
    from rote.training import train

    with pytest.raises(UnsafeCheckpointError, match="--trust-checkpoint"):
        train(None, none, tmp_path / "t", init=path, progress=False)
    with pytest.raises(FileNotFoundError):
        train(None, none, tmp_path / "t", init=path, progress=False, trust_checkpoint=True)
