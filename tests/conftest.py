"""Shared fixtures: small analytic sequences with exactly known truth."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.data.sequence import GroundTruth, ImuData, Sequence

REPO = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):
    # two xdist workers on two cores: one intra-op thread each (oversubscribed torch threads collapse)
    import torch

    torch.set_num_threads(1)
SHARED_DATA = REPO.parent / "shared" / "data"
EUROC_DIR = SHARED_DATA / "euroc"
PYSHOE_DIR = SHARED_DATA / "pyshoe_vicon"


def need_real_data(path: Path) -> None:
    """Skip (with the reason) when the shared recordings are not on this machine."""
    if not path.is_dir():
        pytest.skip(f"real data not available at {path} (see shared/data/README.md)")


def link_sources(folder: Path, sources: list[Path]) -> Path:
    """A new ``folder`` of symlinks to ``sources``: converters read the shared data without a copy."""
    folder.mkdir(parents=True)
    for s in sources:
        (folder / s.name).symlink_to(s.resolve())
    return folder


def convert_linked(fmt: str, sources: list[Path], base: Path) -> Path:
    """The shared recordings ``sources`` (skipped without their folder, :func:`need_real_data`) linked into
    ``base / "src"`` (:func:`link_sources`) and converted by ``fmt``'s converter into ``base / "out"``."""
    from lio.data.converters import convert

    need_real_data(sources[0].parent)
    return convert(fmt, link_sources(base / "src", sources), base / "out", progress=False)


def csv_recording(seq, path: Path) -> tuple[Path, Path]:
    """``seq`` exported as a CSV without its ground truth (as a logger writes one) and its column mapping
    ``path.with_suffix(".yaml")`` for ``lio run --mapping``."""
    import yaml

    from lio.data.exporters import CSV_MAPPING, export_csv

    export_csv(seq.replace(gt=None), path)
    mapping = {k: list(v) if isinstance(v, tuple) else v for k, v in CSV_MAPPING.items() if not k.startswith("gt_")}
    path.with_suffix(".yaml").write_text(yaml.safe_dump(mapping))
    return path, path.with_suffix(".yaml")


def lio_exit_code(argv: list[str]) -> int:
    """The exit status of the command line ``lio ARGV`` run in this process."""
    from lio.cli import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    return exc.value.code


def lio_error_line(argv: list[str], capsys) -> str:
    """``lio ARGV`` run in this process fails with status 2: its last line on stderr, ``lio: error: ...``."""
    capsys.readouterr()
    assert lio_exit_code(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lio: error:")
    return err[-1]


def lio_subprocess(args: list, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python -m lio.cli ARGS`` in a child process, its output captured as text."""
    cmd = [sys.executable, "-m", "lio.cli", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def tiny_train_doc(**optim) -> dict:
    """A ``lio train`` configuration of a tiny IONext (widths 8-64) on the CPU, batches of 16, with the
    ``optim`` settings given."""
    return {
        "model": {"name": "ionext", "options": {"widths": [8, 16, 32, 64], "depths": [1, 1, 1, 1], "fused": False}},
        "data": {"num_workers": 0, "stride_samples": 20, "val_stride_samples": 20},
        "optim": {"batch_size": 16, **optim},
        "trainer": {"accelerator": "cpu"},
    }


@pytest.fixture
def seed_and_one_thread():
    """Torch seeded with 0 and one intra-op thread (restored after): with another process on the two
    cores, OpenMP's barrier waits for a descheduled second thread in every tiny op."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def save_tiny_checkpoint(path: Path, randomise=None) -> Path:
    """A Lightning checkpoint of an untrained tiny IONext (widths 8-64), as ``lio train`` writes one;
    ``randomise(module)`` may set its weights first."""
    return save_model_checkpoint(path, "ionext", {"widths": [8, 16, 32, 64], "depths": [1, 1, 1, 1]}, randomise)


def randomise_weights(module) -> None:
    """Trained-like weights, seeded: every parameter ``N(0, 0.1^2)``, BatchNorm running means ``N(0, 0.5^2)``
    and variances ``U(0.5, 2)``."""
    import torch

    torch.manual_seed(0)
    for p in module.parameters():
        p.data.normal_(0, 0.1)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.normal_(0, 0.5)
            m.running_var.uniform_(0.5, 2.0)


def save_model_checkpoint(path: Path, name: str, options: dict, randomise=None) -> Path:
    """A Lightning checkpoint of the untrained registered model ``name`` with ``options``, as ``lio train``
    writes one; ``randomise(module)`` may set its weights first."""
    import lightning as L

    from lio.config import from_dict, to_dict
    from network.train import TrainConfig, VelocityModule

    cfg = from_dict(TrainConfig, {"model": {"name": name, "options": options}})
    module = VelocityModule(to_dict(cfg))
    if randomise is not None:
        randomise(module)
    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path


def assert_onnx_matches_eager(ckpt: Path, out: Path) -> None:
    """Export checkpoint ``ckpt`` to ONNX at ``out``: ONNX Runtime's velocity and covariance of random
    windows match the eager model's (skipped without onnx / onnxruntime)."""
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    import torch

    from network.export import export_onnx
    from network.model_files import VelocityNet, load_checkpoint_model

    onnx_file = export_onnx(ckpt, out)
    x = torch.randn(3, 6, 200)
    x[:, 5] += 9.81
    with torch.no_grad():
        v_ref, cov_ref = VelocityNet(load_checkpoint_model(ckpt)[0]).eval()(x)
    v, cov = ort.InferenceSession(str(onnx_file)).run(None, {"imu": x.numpy()})
    torch.testing.assert_close(torch.from_numpy(v), v_ref, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(torch.from_numpy(cov), cov_ref, rtol=1e-4, atol=1e-6)


def write_euroc_at_rest(root: Path, names: list[str], duration_s: float = 3.0) -> Path:
    """EuRoC-layout recordings (``<name>/mav0/imu0`` and 8-column ground truth, both 200 Hz) of a device
    at rest, gravity on +z, identity orientation: the converter's smallest valid input."""
    ns = 1_403_636_579_758_555_392 + np.arange(int(duration_s * 200) + 1) * 5_000_000
    imu = "#timestamp\n" + "".join(f"{t},0,0,0,0,0,9.81\n" for t in ns)
    gt = "#timestamp\n" + "".join(f"{t},0,0,0,1,0,0,0\n" for t in ns)
    for name in names:
        for sub, text in (("imu0", imu), ("state_groundtruth_estimate0", gt)):
            (root / name / "mav0" / sub).mkdir(parents=True)
            (root / name / "mav0" / sub / "data.csv").write_text(text)
    return root


def analytic_sequence(
    name: str = "analytic",
    duration_s: float = 10.0,
    rate_hz: float = 200.0,
    yaw_rate_rad_s: float = 0.3,
    v0_w: tuple[float, float, float] = (1.0, 0.5, 0.0),
    a_w: tuple[float, float, float] = (0.0, 0.0, 0.0),
    yaw0_rad: float = 0.2,
    tilt_rad: float = 0.0,
    g: float = 9.81,
) -> Sequence:
    """A body spinning about world z at a constant rate (optionally with a constant tilt)
    while its position follows p(t) = v0 t + a t^2 / 2. IMU and truth are exact."""
    t = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    yaw = yaw0_rad + yaw_rate_rad_s * t
    R_tilt = Rotation.from_rotvec([tilt_rad, 0.0, 0.0])
    R_wb = Rotation.from_euler("z", yaw[:, None]) * R_tilt
    v0, a = np.asarray(v0_w), np.asarray(a_w)
    p = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    v = v0 + a * t[:, None]
    f_w = a - np.array([0.0, 0.0, -g])
    acc_b = R_wb.inv().apply(np.tile(f_w, (len(t), 1)))
    omega_b = R_tilt.inv().apply(np.array([0.0, 0.0, yaw_rate_rad_s]))
    gyro_b = np.broadcast_to(omega_b, p.shape).copy()
    q = R_wb.as_quat()
    return Sequence(
        name=name,
        imu=ImuData(t, gyro_b, acc_b),
        imu_rate_hz=rate_hz,
        gt=GroundTruth(t.copy(), p, q, v),
        device_q_wb_xyzw=q.copy(),
        source="analytic test fixture",
    )


@pytest.fixture
def make_sequence():
    return analytic_sequence
