"""The command line as a user meets it: help, one-line errors, exit codes, the demo."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lio.cli import main


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lio.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("cmd", [[], ["convert"], ["simulate"], ["metrics"], ["demo"]])
def test_help_explains(cmd):
    r = _run(*cmd, "--help")
    assert r.returncode == 0 and "Usage" in r.stdout
    if cmd == ["convert"]:
        for fmt in ("ronin", "ridi", "oxiod", "tlio", "rnin", "imunet", "euroc", "pyshoe"):
            assert fmt in r.stdout


def test_bad_input_gives_one_line_and_exit_2(tmp_path):
    r = _run("convert", "euroc", str(tmp_path / "missing"), str(tmp_path / "out"))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("lio: error: ") and "missing" in r.stderr
    assert "Traceback" not in r.stderr
    r = _run("convert", "nosuchformat", str(tmp_path), str(tmp_path / "out"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    bad = tmp_path / "bad.mat"
    bad.write_bytes(b"MATLAB 5.0 MAT-file truncated")
    r = _run("convert", "pyshoe", str(bad), str(tmp_path / "out2"))
    assert r.returncode == 2 and "bad.mat" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "out2").exists()


def test_existing_output_folder_is_refused(tmp_path):
    out = tmp_path / "sim"
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(out), "--sequences", "3", "--duration", "10"])
    assert e.value.code == 0
    with pytest.raises(SystemExit) as e:
        main(["simulate", str(out), "--sequences", "3", "--duration", "10"])
    assert e.value.code == 2
