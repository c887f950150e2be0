"""Signals through a real ``lio`` process: Ctrl-C and SIGTERM stop at once, kill the workers and leave no
partial folder; a SIGKILLed run's workers exit by themselves and its partial folder is removed by the next
run into that parent; a second writer of one output folder is refused while the first runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import write_euroc_at_rest

from lio.data.simulator import simulate_dataset
from lio.errors import LioError
from lio.evaluation import WorkerPool
from lio.outputs import atomic_output_dir, remove_stale_partials

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="POSIX signals, processes seen in /proc")

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Path:
    """10 walks of 60 s: the train split's 8 take ~15 s per worker to evaluate, long enough to interrupt."""
    return simulate_dataset(tmp_path_factory.mktemp("sig") / "sim", 10, 60.0, seed=0, progress=False)


def _children(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (from /proc's parent links)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            kids.setdefault(int(fields[1]), []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for k in kids.get(todo.pop(), []):
            out.append(k)
            todo.append(k)
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie waiting for its parent to collect it counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _partials(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".partial-" in p.name)


def _start(args: list, log: Path) -> subprocess.Popen:
    fh = open(log, "w")
    cmd = [sys.executable, "-m", "lio.cli", *map(str, args)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=fh, env=ENV)


def _wait_for(cond, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _start_evaluate(sim: Path, out: Path, log: Path) -> tuple[subprocess.Popen, list[int]]:
    """``lio evaluate`` with 2 workers, returned once its partial folder and both workers exist."""
    proc = _start(["evaluate", sim, "--oracle", "0.1", "--workers", "2", "--split", "train", "--out", out], log)
    _wait_for(lambda: _partials(out.parent) and len(_workers(proc.pid)) >= 2 or proc.poll() is not None, 60, "workers")
    assert proc.poll() is None, log.read_text()
    time.sleep(1.0)  # the workers are busy with their first sequences
    return proc, _children(proc.pid)


def _workers(pid: int) -> list[int]:
    out = []
    for k in _children(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes():
                out.append(k)
        except OSError:
            pass
    return out


@pytest.mark.parametrize(
    "sig,code,line", [(signal.SIGINT, 130, "lio: interrupted"), (signal.SIGTERM, 143, "lio: terminated")]
)
def test_signal_stops_evaluate_and_its_workers(sim, tmp_path, sig, code, line):
    out, log = tmp_path / "ev", tmp_path / "err.txt"
    proc, kids = _start_evaluate(sim, out, log)
    t0 = time.monotonic()
    proc.send_signal(sig)
    rc = proc.wait(timeout=20)
    took = time.monotonic() - t0
    err = log.read_text()
    assert rc == code, err
    assert took < 5.0, f"took {took:.1f} s to stop"
    assert err.rstrip().splitlines()[-1] == line and "Traceback" not in err, err
    assert not out.exists() and _partials(tmp_path) == []
    _wait_for(lambda: not any(_alive(k) for k in kids), 5, "the workers to exit")


def test_sigint_stops_tune_and_its_workers(sim, tmp_path):
    out, log = tmp_path / "tune", tmp_path / "err.txt"
    args = ["tune", sim, "--oracle", "0.1", "--workers", "2", "--split", "train", "--trials", "5", "--out", out]
    proc = _start(args, log)
    _wait_for(lambda: len(_workers(proc.pid)) >= 2 or proc.poll() is not None, 60, "workers")
    assert proc.poll() is None, log.read_text()
    time.sleep(1.0)
    kids = _children(proc.pid)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=20)
    err = log.read_text()
    assert rc == 130 and time.monotonic() - t0 < 5.0, err
    assert err.rstrip().splitlines()[-1] == "lio: interrupted" and "Traceback" not in err, err
    assert _partials(tmp_path) == []
    _wait_for(lambda: not any(_alive(k) for k in kids), 5, "the workers to exit")


def test_sigkill_leaves_no_workers_and_the_next_run_cleans_up(sim, tmp_path):
    out, log = tmp_path / "ev", tmp_path / "err.txt"
    proc, kids = _start_evaluate(sim, out, log)
    # a second run writing the same folder is refused at once, while the first one runs
    args = ["evaluate", str(sim), "--oracle", "0.1", "--split", "train", "--out", str(out)]
    second = subprocess.run(
        [sys.executable, "-m", "lio.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
    )
    assert second.returncode == 2 and "Traceback" not in second.stderr, second.stderr
    assert second.stderr.strip().splitlines() == [second.stderr.strip()]
    assert "another lio process" in second.stderr and f"pid {proc.pid}" in second.stderr
    proc.kill()
    proc.wait(timeout=10)
    _wait_for(lambda: not any(_alive(k) for k in kids), 5, "the orphaned workers to exit")
    assert len(_partials(tmp_path)) == 1  # nothing could remove it
    simulate_dataset(tmp_path / "next", 1, 5.0, seed=0, progress=False)
    assert _partials(tmp_path) == []  # the next run into this folder removed the dead run's partial
    assert sorted(p.name for p in tmp_path.iterdir()) == ["err.txt", "next"]


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_simulate_and_convert_removes_the_partial_folder(tmp_path, sig, code):
    euroc = write_euroc_at_rest(tmp_path / "euroc", [f"S_{i:02d}" for i in range(20)], 60.0)
    runs = {
        tmp_path / "s": ["simulate", tmp_path / "s", "--sequences", "60", "--duration", "60"],
        tmp_path / "c": ["convert", "euroc", euroc, tmp_path / "c"],
    }
    for out, args in runs.items():
        log = tmp_path / f"{out.name}.txt"
        proc = _start(args, log)
        _wait_for(lambda p=proc: _partials(tmp_path) or p.poll() is not None, 60, "the partial folder")
        time.sleep(0.5)
        assert proc.poll() is None, log.read_text()
        proc.send_signal(sig)
        rc = proc.wait(timeout=20)
        err = log.read_text()
        assert rc == code and "Traceback" not in err, err
        assert _partials(tmp_path) == [] and not out.exists(), args[0]


# ------------------------------------------------------------------------------------------------ in-process


def _fail_or_sleep(job: dict) -> int:
    if job["fail"]:
        raise LioError("bad sequence", path=job["name"])
    time.sleep(60.0)
    return 0


def test_a_failing_job_kills_the_other_workers_at_once():
    jobs = [{"name": "slow", "fail": False}, {"name": "bad.h5", "fail": True}, {"name": "queued", "fail": False}]
    t0 = time.monotonic()
    with pytest.raises(LioError, match="bad.h5"), WorkerPool(2) as pool:
        list(pool.map(_fail_or_sleep, jobs))
    assert time.monotonic() - t0 < 30.0  # not the 60 s of the sleeping job
    assert not [k for k in _workers(os.getpid()) if _alive(k)]


def test_partial_folders_are_locked_named_and_cleaned(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".old.partial-{dead_pid}-0123abcd"
    (stale / "sub").mkdir(parents=True)
    mine_unlocked = tmp_path / f".other.partial-{os.getpid()}-89abcdef"  # a live pid: not touched
    mine_unlocked.mkdir()
    with atomic_output_dir(tmp_path / "out") as work:
        assert work.name.startswith(".lio-") and f".partial-{os.getpid()}-" in work.name
        assert not stale.exists() and mine_unlocked.exists()
        with pytest.raises(LioError, match="another lio process"):
            with atomic_output_dir(tmp_path / "out"):
                pass
        (work / "a.txt").write_text("a")
    assert (tmp_path / "out" / "a.txt").read_text() == "a"
    assert remove_stale_partials(tmp_path) == [] and mine_unlocked.exists()


def test_output_that_appeared_meanwhile_is_one_error(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(LioError, match="appeared while this run was writing"):
        with atomic_output_dir(out) as work:
            (work / "mine.txt").write_text("mine")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
    assert sorted(p.name for p in out.iterdir()) == ["theirs.txt"] and _partials(tmp_path) == []


def test_an_interrupt_swallowed_by_a_callback_is_delivered_again():
    """SIGTERM handled inside a __del__ (Python can only report the KeyboardInterrupt raised there): it is
    raised again in ordinary code, and the exit status is SIGTERM's."""
    from lio.cli import _Signals

    class Finaliser:
        def __del__(self) -> None:
            signal.raise_signal(signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt), _Signals() as signals:
        Finaliser()  # collected at once: its __del__ swallows the first KeyboardInterrupt
        time.sleep(5.0)
    assert signals.exit_code() == 143
    assert signal.getsignal(signal.SIGTERM) is before


def test_without_file_locks_the_pid_decides(tmp_path, monkeypatch):
    """On a file system without flock, a partial folder is in use while its pid lives."""
    import lio.outputs

    monkeypatch.setattr(lio.outputs, "_lock", lambda folder: (None, False))
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".out.partial-{int(dead.stdout)}-0123abcd"
    live = tmp_path / f".busy.partial-{os.getpid()}-0123abcd"
    stale.mkdir()
    live.mkdir()
    with pytest.raises(LioError, match=f"pid {os.getpid()}"):
        with atomic_output_dir(tmp_path / "busy"):
            pass
    with atomic_output_dir(tmp_path / "out") as work:
        (work / "a.txt").write_text("a")
    assert not stale.exists() and live.exists() and (tmp_path / "out" / "a.txt").exists()
