"""The resumable batch runner and atomic writes (rote.utils.parallel)."""

import os

import numpy as np
import pytest

from rote.utils.atomic import atomic_open, atomic_save_npy, atomic_write_text
from rote.utils.parallel import BACKENDS, BatchError, Task, register_backend, run_batch


def write_square(path, value, fail=False):
    """Module-level (picklable) task: writes value**2 to `path`."""
    if fail:
        raise RuntimeError(f"boom at {value}")
    atomic_write_text(path, str(value * value))
    return value * value


def tasks_for(tmp_path, n, fail_at=None):
    return [Task(f"t{i}", (str(tmp_path / f"{i}.txt"), i, i == fail_at), [tmp_path / f"{i}.txt"]) for i in range(n)]


@pytest.mark.parametrize("workers,backend", [(1, None), (2, None), (2, "thread")])
def test_runs_all_then_skips_finished(tmp_path, workers, backend):
    res = run_batch(write_square, tasks_for(tmp_path, 6), workers=workers, backend=backend, progress=False)
    assert sorted(res.ran) == [f"t{i}" for i in range(6)] and res.skipped == []
    assert res.results["t4"] == 16
    assert [(tmp_path / f"{i}.txt").read_text() for i in range(6)] == [str(i * i) for i in range(6)]
    (tmp_path / "2.txt").unlink()
    again = run_batch(write_square, tasks_for(tmp_path, 6), workers=workers, backend=backend, progress=False)
    assert again.ran == ["t2"] and len(again.skipped) == 5


@pytest.mark.parametrize("workers,backend", [(1, None), (2, None), (2, "thread")])
def test_failure_keeps_finished_work_and_resumes(tmp_path, workers, backend):
    with pytest.raises(BatchError, match=r"task 't3' failed: RuntimeError: boom at 3") as err:
        run_batch(write_square, tasks_for(tmp_path, 5, fail_at=3), workers=workers, backend=backend, progress=False)
    assert "run again to resume" in str(err.value)
    assert not (tmp_path / "3.txt").exists()
    if workers == 1:  # serial: everything before the failure is on disk
        assert all((tmp_path / f"{i}.txt").exists() for i in range(3))
    done_before = {i for i in range(5) if (tmp_path / f"{i}.txt").exists()}
    res = run_batch(write_square, tasks_for(tmp_path, 5), workers=workers, backend=backend, progress=False)
    assert set(res.ran) == {f"t{i}" for i in range(5) if i not in done_before}
    assert all((tmp_path / f"{i}.txt").read_text() == str(i * i) for i in range(5))
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_closures_run_serially_and_callbacks_fire(tmp_path):
    seen = []
    res = run_batch(
        lambda x: x + 1,
        [Task(str(i), (i,)) for i in range(3)],
        workers=1,
        progress=False,
        on_result=lambda task, r: seen.append((task.key, r)),
    )
    assert seen == [("0", 1), ("1", 2), ("2", 3)] and res.results == {"0": 1, "1": 2, "2": 3}


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        run_batch(write_square, [Task("a"), Task("a")], progress=False)
    with pytest.raises(ValueError, match="unknown batch backend 'nope'"):
        run_batch(write_square, [Task("a")], backend="nope", progress=False)
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        run_batch(write_square, [Task("a")], workers=0, progress=False)


def test_custom_backend_is_used(tmp_path):
    calls = []

    def reverse(fn, tasks, workers, initializer, initargs, on_done):
        calls.append(workers)
        for task in reversed(tasks):
            on_done(task, fn(*task.args))

    register_backend("test-reverse", reverse)
    try:
        order = []
        run_batch(
            lambda i: order.append(i),
            [Task(str(i), (i,)) for i in range(3)],
            workers=2,
            backend="test-reverse",
            progress=False,
        )
        assert order == [2, 1, 0] and calls == [2]
    finally:
        BACKENDS.pop("test-reverse")


def test_atomic_open_leaves_old_file_on_error(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(target) as f:
            f.write(b"half")
            raise RuntimeError("crash mid-write")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["out.bin"]
    atomic_save_npy(tmp_path / "sub" / "a.npy", np.arange(3, dtype=np.float32))
    np.testing.assert_array_equal(np.load(tmp_path / "sub" / "a.npy"), [0, 1, 2])
    with pytest.raises(ValueError, match="writes only"):
        with atomic_open(target, "r"):
            pass
