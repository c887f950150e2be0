"""A disk that refuses writes (issue 27, items 14 and 15): every writer of lio says so in one line naming the
user's file, exits 2, leaves nothing behind, and never hangs or aborts; a signal ends lio within 3 s.

The real CLI runs in a child process whose files may not grow past a few bytes (``RLIMIT_FSIZE``; Python
ignores SIGXFSZ, so a write past the limit fails with EFBIG "File too large", as a full disk fails with
ENOSPC), so every real writer meets the failure: the TUM and PNG writers, the Rerun recording, torch's
archive writer behind ``.pt2``, the ONNX bytes, the training checkpoints and the CSV logger. Where this
process may mount one, a small tmpfs gives the true ENOSPC as well. In-process cases inject ENOSPC where
the failure must come at a chosen moment (after the first checkpoint).
"""

from __future__ import annotations

import errno
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO, save_tiny_checkpoint, tiny_train_doc

from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_dataset, simulate_sequence
from lio.errors import LioError
from lio.outputs import WriteError, atomic_write_text
from network.data import WindowDataModule
from network.train import load_train_config

ENV = dict(os.environ, PYTHONPATH=str(REPO), RERUN_TELEMETRY_ENABLED="false")


def _limited(limit_bytes: int):
    """``preexec_fn``: no file of the child may grow past ``limit_bytes``."""

    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return apply


def _lio_cmd(args: list) -> list[str]:
    return [sys.executable, "-m", "lio.cli", *map(str, args)]


def lio_on_a_failing_disk(args: list, limit_bytes: int, timeout: float = 300) -> subprocess.CompletedProcess:
    """``lio ARGS`` in a child whose files may not grow past ``limit_bytes``."""
    return subprocess.run(
        _lio_cmd(args), capture_output=True, text=True, timeout=timeout, env=ENV, preexec_fn=_limited(limit_bytes)
    )


def one_error_line(r: subprocess.CompletedProcess) -> str:
    """Exit status 2 (no abort, no traceback) and exactly one ``lio: error:`` line: that line."""
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert "Traceback" not in r.stderr and "terminate called" not in r.stderr, r.stderr[-3000:]
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("lio: error:")]
    assert len(lines) == 1, r.stderr[-3000:]
    assert ".lio-" not in lines[0] and ".partial" not in lines[0] and ".tmp" not in lines[0], lines[0]
    return lines[0]


def hidden(folder: Path) -> list[str]:
    """Temporary files and partial folders lio left in ``folder``."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("full_disk")
    seq = write_sequence(simulate_sequence("walk", 30.0, seed=4), d / "walk.h5")
    ckpt = save_tiny_checkpoint(d / "tiny.ckpt")
    data = d / "data"
    simulate_dataset(data, n_sequences=4, duration_s=15.0, seed=3, progress=False)
    doc = tiny_train_doc(max_epochs=1, nll_start_epoch=1, checkpoint_every_n_steps=2, limit_train_batches=3)
    doc["optim"]["limit_val_batches"] = 1
    doc["data"]["cache_dir"] = str(d / "cache")
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(doc))
    tc = load_train_config(cfg, data=data)
    WindowDataModule(tc.data, tc.optim.batch_size, seed=tc.optim.seed).setup("fit")  # the window cache, written here
    return {"seq": seq, "ckpt": ckpt, "data": data, "cfg": cfg}


# ----------------------------------------------------------------------------- lio filter / run --rerun


@pytest.mark.parametrize(
    ("limit", "file"),
    [(1000, "ekf.tum"), (100_000, "trajectory.png"), (300_000, "recording.rrd")],
)
def test_filter_with_rerun_on_a_failing_disk_is_one_line(inputs, tmp_path, limit, file):
    """The first file too large for the limit is named, by its place in --out (not the partial folder)."""
    out = tmp_path / "f"
    args = ["filter", inputs["seq"], "--oracle", "0.1", "--methods", "ekf,smoother", "--rerun", "--out", out]
    t0 = time.monotonic()
    line = one_error_line(lio_on_a_failing_disk(args, limit))
    assert line == f"lio: error: {out / file}: cannot write: File too large", line
    assert not out.exists() and hidden(tmp_path) == []
    assert time.monotonic() - t0 < 60.0


def test_run_with_a_recording_on_a_failing_disk_is_one_line(inputs, tmp_path):
    """lio run (the pretrained model, the recording at the end): it gave the SDK's RuntimeError, exit 1."""
    out = tmp_path / "r"
    r = lio_on_a_failing_disk(["run", inputs["seq"], "--model", "sim", "--out", out], 300_000)
    assert one_error_line(r) == f"lio: error: {out / 'recording.rrd'}: cannot write: File too large"
    assert not out.exists() and hidden(tmp_path) == []


def _wait_for(cond, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.005)
    return False


@pytest.mark.parametrize(("sig", "delay_s"), [(signal.SIGTERM, 0.1), (signal.SIGTERM, 1.2), (signal.SIGINT, 0.6)])
def test_a_signal_ends_filter_rerun_on_a_failing_disk_within_3_s(inputs, tmp_path, sig, delay_s):
    """The signal arrives ``delay_s`` into the writing of the outputs (about 2 s: TUM files, plot, recording)
    to a disk that refuses the recording: lio ends within 3 s, as interrupted (or, where its own error came
    first, with it), leaving nothing. (The SDK's file writer used to hang here at 0 % CPU, deaf to signals.)"""
    out = tmp_path / "f"
    args = ["filter", inputs["seq"], "--oracle", "0.1", "--methods", "ekf,smoother", "--rerun", "--out", out]
    proc = subprocess.Popen(
        _lio_cmd(args),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        preexec_fn=_limited(300_000),
    )
    try:
        assert _wait_for(lambda: hidden(tmp_path) or proc.poll() is not None, 120), "no partial folder"
        time.sleep(delay_s)
        t0 = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=3.0)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert waited < 3.0
    assert "Traceback" not in err, err[-2000:]
    if proc.returncode in (2, -sig):  # its own error came first (then, ending, the signal's default action)
        assert err.rstrip().splitlines()[-1].endswith("recording.rrd: cannot write: File too large"), err[-2000:]
    else:
        assert proc.returncode == 128 + sig, (proc.returncode, err[-2000:])
        assert err.rstrip().splitlines()[-1] == ("lio: terminated" if sig == signal.SIGTERM else "lio: interrupted")
    assert not out.exists() and hidden(tmp_path) == []


# ----------------------------------------------------------------------------- lio export


@pytest.mark.parametrize("name", ["m.pt2", "m.onnx"])
def test_export_on_a_failing_disk_is_one_line_not_an_abort(inputs, tmp_path, name):
    """.pt2 aborted in C++ (``terminate ... c10::Error``, exit 134); .onnx named no file."""
    if name.endswith(".onnx"):
        pytest.importorskip("onnx")
    out = tmp_path / name
    line = one_error_line(lio_on_a_failing_disk(["export", inputs["ckpt"], out], 2000))
    assert line == f"lio: error: {out}: cannot write: File too large", line
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- lio train


def test_train_on_a_failing_disk_leaves_no_run_folder(inputs, tmp_path):
    """A failure before the first checkpoint (here the CSV logger's and the checkpoint's writes): one line,
    and no run folder without a checkpoint is left (it gave a traceback, exit 1, a folder without one)."""
    out = tmp_path / "run"
    r = lio_on_a_failing_disk(["train", inputs["cfg"], "--data", inputs["data"], "--out", out], 1000)
    line = one_error_line(r)
    assert line.startswith(f"lio: error: {out}") and "cannot write: File too large" in line, line
    assert not out.exists() and hidden(tmp_path) == []


def test_train_failing_after_a_checkpoint_keeps_a_resumable_run(inputs, tmp_path, monkeypatch):
    """The disk fills after the first checkpoint: the run folder stays with that checkpoint, and the one error
    says how to go on (--resume); the resumed run completes."""
    import torch

    import network.train as nt

    real = nt.atomic_write_bytes
    calls: list[Path] = []

    def fills_after_one(path, data):
        calls.append(Path(path))
        if len(calls) > 1:
            raise WriteError(path, os.strerror(errno.ENOSPC), errno.ENOSPC)
        return real(path, data)

    cfg = nt.load_train_config(inputs["cfg"], data=inputs["data"])
    out = tmp_path / "run"
    monkeypatch.setattr(nt, "atomic_write_bytes", fills_after_one)
    with pytest.raises(WriteError, match="No space left on device.*then --resume") as e:
        nt.train(cfg, out, progress=False)
    assert "last.ckpt" in str(e.value)
    last = out / "checkpoints" / "last.ckpt"
    assert torch.load(last, map_location="cpu", weights_only=True)["global_step"] == 2
    assert hidden(out / "checkpoints") == []
    monkeypatch.setattr(nt, "atomic_write_bytes", real)
    summary = nt.train(cfg, out, resume=True, progress=False)
    assert summary["global_step"] == 3


# ----------------------------------------------------------------------------- in-process ENOSPC


class _FillingFile:
    """A file object whose writes fail with ENOSPC once ``room`` bytes were written (as a full disk's)."""

    def __init__(self, fh, room: int) -> None:
        self.fh, self.room = fh, room

    def write(self, data) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.fh.write(data)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.fh.close()

    def __getattr__(self, name):
        return getattr(self.fh, name)


def test_atomic_write_on_a_full_disk_names_the_file_and_keeps_the_old_one(tmp_path, monkeypatch):
    import builtins

    import lio.outputs

    path = tmp_path / "notes.txt"
    atomic_write_text(path, "old\n")
    monkeypatch.setattr(lio.outputs, "open", lambda *a, **k: _FillingFile(builtins.open(*a, **k), 3), raising=False)
    with pytest.raises(WriteError) as e:
        atomic_write_text(path, "new text\n")
    assert str(e.value) == f"{path}: cannot write: No space left on device" and e.value.errno == errno.ENOSPC
    assert isinstance(e.value, LioError)
    assert path.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


# ----------------------------------------------------------------------------- a real full disk (tmpfs)


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 300 kB tmpfs (skipped where this process may not mount one)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("cannot mount a tmpfs (not root); the RLIMIT_FSIZE cases stand in for it")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (not root); the RLIMIT_FSIZE cases stand in for it")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_real_full_disk(inputs, small_tmpfs):
    """ENOSPC from the kernel: lio filter --rerun (its TUM files and plot fit, its 1.1 MB recording does not) and
    lio export .pt2 (0.7 MB) each one line naming the file, the tmpfs left empty."""
    cases = [
        (["filter", inputs["seq"], "--oracle", "0.1", "--rerun", "--out", small_tmpfs / "f"], "f/recording.rrd"),
        (["export", inputs["ckpt"], small_tmpfs / "m.pt2"], "m.pt2"),
    ]
    for args, file in cases:
        r = subprocess.run(_lio_cmd(args), capture_output=True, text=True, timeout=300, env=ENV)
        line = one_error_line(r)
        assert line == f"lio: error: {small_tmpfs / file}: cannot write: No space left on device", line
        assert list(small_tmpfs.iterdir()) == []
