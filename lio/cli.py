"""The ``lio`` command line: thin wrappers over the library (parse arguments, call, print).

Heavy modules are imported inside each command so that ``lio --help`` stays fast.
Bad input raises :class:`~lio.errors.LioError`; :func:`main` prints it as one line on
stderr and exits with status 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from lio.errors import LioError

if TYPE_CHECKING:
    from lio.tuning import TuningReport

_FILTER_CONFIG_HELP = (
    "YAML with ekf: / smoother: / velocity_rts: mappings of filter.ekf.EkfConfig / "
    "filter.smoother.SmootherConfig / filter.velocity_rts.VelocityRtsConfig fields (ekf: and smoother: "
    "share the sections imu: and init:; see docs/architecture.md)."
)
_CHECKPOINT_HELP = (
    "Trained model: a .ckpt from lio train, a .pt2 / .onnx from lio export, or a pretrained model's name "
    "(lio models --pretrained; its filter.yaml is then the default --config)."
)
app = typer.Typer(
    name="lio",
    help="Learned inertial odometry: IONext velocity + covariance, fused by an error-state EKF and a gtsam "
    "smoother. Data is converted once into canonical HDF5 sequences (one file per recording, plus splits.json).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain help: rich markup would swallow "[s]", "[default: ...]" in help texts
)


class Format(str, Enum):
    ronin = "ronin"
    ridi = "ridi"
    oxiod = "oxiod"
    tlio = "tlio"
    rnin = "rnin"
    imunet = "imunet"
    euroc = "euroc"
    tumvi = "tumvi"
    pyshoe = "pyshoe"
    csv = "csv"
    rosbag = "rosbag"


class CsvPreset(str, Enum):
    phyphox = "phyphox"
    sensorlogger = "sensorlogger"
    getsensordata = "getsensordata"


class Align(str, Enum):
    none = "none"
    posyaw = "posyaw"
    se3 = "se3"
    sim3 = "sim3"


class Runtime(str, Enum):
    torch = "torch"
    onnx = "onnx"


_RUNTIME_HELP = "Network inference: torch, or onnx (ONNX Runtime; an .onnx model always runs on it)."


class ImuGrade(str, Enum):
    phone = "phone"
    consumer = "consumer"
    ideal = "ideal"


@app.command()
def convert(
    fmt: Format = typer.Argument(..., metavar="FORMAT", help="Source data set layout (see above)."),
    src: Path = typer.Argument(
        ...,
        metavar="SRC",
        help="The data set's root folder (or one sequence's folder/file; csv: FILE|DIR; rosbag: BAG).",
    ),
    out_dir: Path = typer.Argument(
        ..., metavar="OUT_DIR", help="New folder: one canonical <sequence>.h5 per recording + splits.json."
    ),
    imu_rate_hz: float = typer.Option(200.0, "--rate", help="Uniform IMU rate to resample to [Hz]."),
    seed: int = typer.Option(0, help="Seed of the 8:1:1 split used where the data set has no official lists."),
    max_gap: float = typer.Option(
        5.0, "--max-gap", help="Refuse a recording with a raw IMU gap longer than this [s] (inf: fill every gap)."
    ),
    imu_topic: str | None = typer.Option(
        None, "--imu-topic", help="rosbag: the sensor_msgs/Imu topic (without: list them)."
    ),
    gt_topic: str | None = typer.Option(
        None,
        "--gt-topic",
        help="rosbag: ground truth, PoseStamped, PoseWithCovarianceStamped, TransformStamped or Odometry.",
    ),
    preset: CsvPreset | None = typer.Option(
        None,
        "--preset",
        help="csv: a phone logger's export: phyphox (Acceleration with g + Gyroscope), sensorlogger (Sensor "
        "Logger folders), getsensordata (GetSensorData/IPIN .txt logs).",
    ),
    config: Path | None = typer.Option(
        None, "--config", help="csv: YAML column mapping (the keys of the options below)."
    ),
    time_col: str | None = typer.Option(None, "--time-col", help="csv: the time column's name."),
    time_unit: str | None = typer.Option(None, "--time-unit", help="csv: s, ms, us or ns [default: s]."),
    acc_cols: str | None = typer.Option(
        None, "--acc-cols", help="csv: accelerometer x,y,z column names (gravity included)."
    ),
    acc_unit: str | None = typer.Option(None, "--acc-unit", help="csv: m/s2 or g [default: m/s2]."),
    acc_sign: int | None = typer.Option(
        None, "--acc-sign", help="csv: -1 where the file holds minus the specific force."
    ),
    gyro_cols: str | None = typer.Option(None, "--gyro-cols", help="csv: gyroscope x,y,z column names."),
    gyro_unit: str | None = typer.Option(None, "--gyro-unit", help="csv: rad/s or deg/s [default: rad/s]."),
    axes: str | None = typer.Option(None, "--axes", help="csv: body axes in sensor axes, a rotation, e.g. x,-y,-z."),
    gt_p_cols: str | None = typer.Option(None, "--gt-p-cols", help="csv: ground-truth position x,y,z columns [m]."),
    gt_q_cols: str | None = typer.Option(
        None, "--gt-q-cols", help="csv: ground-truth quaternion columns, x,y,z,w order."
    ),
) -> None:
    """Convert a public data set, or your own recording, into canonical sequences.

    Formats: ronin (data.hdf5 + info.json), ridi and imunet (processed/data.csv), oxiod (imuK.csv +
    viK.csv), tlio (imu0_resampled.npy), rnin (SenseINS.csv), euroc and tumvi (ASL mav0/ layout), pyshoe
    (.mat with Vicon positions); csv (a column mapping, or --preset phyphox | sensorlogger | getsensordata;
    separate accelerometer and gyroscope files are joined), rosbag (ROS 1 .bag, ROS 2 .db3/.mcap). The IMU is
    resampled to a uniform rate, frames/units/quaternion order are turned into lio's conventions, and the
    output folder appears only when everything succeeded.
    """
    from lio.data.converters import convert as run

    options = {
        "imu_topic": imu_topic,
        "gt_topic": gt_topic,
        "preset": None if preset is None else preset.value,
        "config": config,
        "time_col": time_col,
        "time_unit": time_unit,
        "acc_cols": acc_cols,
        "acc_unit": acc_unit,
        "acc_sign": acc_sign,
        "gyro_cols": gyro_cols,
        "gyro_unit": gyro_unit,
        "axes": axes,
        "gt_p_cols": gt_p_cols,
        "gt_q_cols": gt_q_cols,
    }
    out = run(fmt.value, src, out_dir, imu_rate_hz=imu_rate_hz, seed=seed, max_gap_s=max_gap, options=options)
    n = len(list(out.glob("*.h5")))
    typer.echo(f"wrote {n} sequences and splits.json to {out}")


@app.command()
def simulate(
    out_dir: Path = typer.Argument(
        ..., metavar="OUT_DIR", help="New folder: sim_000.h5, sim_001.h5, ... and splits.json."
    ),
    sequences: int = typer.Option(10, "--sequences", "-n", min=1, help="Number of sequences."),
    duration: float = typer.Option(120.0, "--duration", min=2.0, help="Duration of each sequence [s]."),
    seed: int = typer.Option(0, help="Master seed; the output is deterministic per seed."),
    imu: ImuGrade = typer.Option(ImuGrade.phone, "--imu", help="IMU error model grade (ideal: no errors)."),
    imu_rate_hz: float = typer.Option(200.0, "--rate", help="IMU rate [Hz]."),
) -> None:
    """Simulate pedestrians carrying a phone, with exact ground truth.

    Walking with speed-dependent cadence, bounce, sway, stops, turns and stairs; the device is handheld,
    in a pocket or in a bag; the IMU has white noise, bias instability and turn-on bias. The split is 8:1:1.
    """
    from lio.data.simulator import simulate_dataset

    out = simulate_dataset(
        out_dir, n_sequences=sequences, duration_s=duration, seed=seed, imu_grade=imu.value, imu_rate_hz=imu_rate_hz
    )
    typer.echo(f"wrote {sequences} simulated sequences and splits.json to {out}")


@app.command()
def metrics(
    est: Path = typer.Argument(..., metavar="EST.tum", help="Estimated trajectory, TUM format (t x y z qx qy qz qw)."),
    reference: Path = typer.Argument(..., metavar="REFERENCE.h5", help="Canonical sequence with ground truth."),
    rte_window: float = typer.Option(60.0, "--rte-window", help="RTE window D [s]."),
    grid: float = typer.Option(1.0, "--length-grid", help="Time grid spacing for path lengths (ALE) [s]."),
    two_d: bool = typer.Option(False, "--2d", help="Horizontal (x, y) errors only."),
    ronin: bool = typer.Option(False, "--ronin", help="RoNIN-compatible per-component RMSE (Euclidean/sqrt(dims))."),
    armse: bool = typer.Option(
        False, "--armse", help="Also armse_m: PyShoe's yaw-aligned 2-D average RMSE (foot-mounted INS metric)."
    ),
    align: Align = typer.Option(
        Align.none,
        "--align",
        help="Align the estimate to the ground truth before scoring: none (the paper's protocol: only the shared "
        "start), posyaw (yaw about gravity + translation, as ov_eval), se3 (Umeyama rigid), sim3 (with scale).",
    ),
) -> None:
    """Score a trajectory against a sequence's ground truth; prints JSON to stdout.

    Keys (metres, seconds): ate_m (RMSE of the position error), rte_m (RMSE of the D-second displacement
    error), ale_m (|path length difference|), length_m and duration_s of the ground truth over the shared
    span. The estimate is shifted to the ground-truth position at its first timestamp, then aligned
    by --align (fitted on all shared samples; ATE changes, ALE only with sim3's scale, RTE with the rotation).
    """
    from lio.data.sequence import read_sequence
    from lio.metrics import MetricOptions, armse_2d_yaw_aligned, score_trajectory
    from lio.trajectory import read_tum

    traj = read_tum(est)
    seq = read_sequence(reference)
    if seq.gt is None:
        raise LioError("has no ground truth to score against", path=reference, field="gt")
    opts = MetricOptions(
        rte_window_s=rte_window, length_grid_s=grid, dims=2 if two_d else 3, ronin=ronin, align=align.value
    )
    result = score_trajectory(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m, opts)
    if armse:
        result["armse_m"] = armse_2d_yaw_aligned(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
    typer.echo(json.dumps(result, indent=2))


@app.command()
def train(
    config: Path = typer.Argument(
        ...,
        metavar="CONFIG",
        help="Training configuration: a YAML file or a shipped name (small, ionext, models/ctin; `lio configs`).",
    ),
    data: Path | None = typer.Option(
        None, "--data", help="Canonical data set folder with splits.json (train and val lists); overrides data.dir."
    ),
    settings: list[str] = typer.Option(
        [], "--set", metavar="KEY.PATH=VALUE", help="Override one config value (repeatable): --set model.name=ctin."
    ),
    out: Path = typer.Option(
        Path("runs/run"),
        "--out",
        help="Run folder, new or empty: config.yaml, checkpoints/best.ckpt and last.ckpt, logs/version_K/metrics.csv.",
    ),
    max_epochs: int | None = typer.Option(None, "--max-epochs", help="Overrides optim.max_epochs."),
    resume: bool = typer.Option(False, "--resume", help="Continue exactly where the run in --out stopped."),
) -> None:
    """Train a registered model (lio models) on 1 s windows: MSE warm-up, then Gaussian NLL.

    Adam lr 1e-4, batch 512, ReduceLROnPlateau, stop when lr < 1e-6 (the paper's recipe), with
    checkpoints every N steps so that a killed run resumes with --resume where it stopped. Prints a JSON
    summary (steps, epochs, checkpoints, validation metrics); use checkpoints/best.ckpt with lio filter.
    """
    from network.train import load_train_config
    from network.train import train as run_training

    cfg = load_train_config(config, data=data, max_epochs=max_epochs, overrides=settings)
    summary = run_training(cfg, out, resume=resume)
    if summary.pop("global_rank") == 0:  # DDP: every process returns; one reports
        typer.echo(json.dumps(summary, indent=2))


class Quantize(str, Enum):
    int8 = "int8"


def _calibration_windows(checkpoint: Path, meta: dict[str, Any], data: Path, split: str, n: int) -> Any:
    """Up to ``n`` windows of ``split`` of the data folder ``data``, evenly spread over it, cut as the inputs
    of the network with export metadata ``meta`` (window length, orientation source) by the one window builder."""
    import tempfile

    import numpy as np

    from lio.data.windows import WindowConfig, WindowDataset
    from lio.inference import check_trained_rate

    rate_hz = float(meta["imu_rate_hz"])
    config = WindowConfig(
        window_s=int(meta["window_samples"]) / rate_hz, orientation_source=meta.get("orientation_source", "gt")
    )
    with tempfile.TemporaryDirectory() as tmp:
        ds = WindowDataset.from_split(data, split, config, cache_dir=tmp, require_targets=False)
        check_trained_rate(rate_hz, checkpoint, ds.imu_rate_hz, data)
        pick = np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(np.int64))
        return ds.__getitems__(pick)["imu"]


@app.command()
def export(
    checkpoint: Path = typer.Argument(
        ..., metavar="CKPT", help="Training checkpoint (runs/<run>/checkpoints/best.ckpt)."
    ),
    out: Path = typer.Argument(
        ...,
        metavar="OUT.pt2|OUT.onnx",
        help="Output file: .pt2 (torch.export program; .pt is taken as .pt2) or .onnx (replaced if it exists).",
    ),
    quantize: Quantize | None = typer.Option(
        None,
        "--quantize",
        help="int8: static int8 quantization of the .onnx (its pointwise convolutions; see docs/models.md), "
        "calibrated on --calibration-data.",
    ),
    calibration_data: Path | None = typer.Option(
        None, "--calibration-data", metavar="DATA_DIR", help="--quantize: data set folder to calibrate on."
    ),
    split: str = typer.Option("train", "--split", help="--quantize: the list of splits.json to calibrate on."),
    calibration_windows: int = typer.Option(
        1024, "--calibration-windows", min=1, help="--quantize: at most this many windows, evenly spread."
    ),
) -> None:
    """Export a trained model with its config embedded: imu (B, 6, W) -> (v_mean, cov), any batch size.

    .pt2 is a torch.export program: it loads with torch alone (torch.export.load(path, extra_files=...)
    .module(), metadata in the extra file lio.json). .onnx traces IONext's 2-D form, a dynamic batch
    axis (metadata property lio.json) for ONNX Runtime and other runtimes; --quantize int8 makes it an int8
    (QDQ) graph calibrated on 1 s windows of a data set, which loads like any .onnx. Both are accepted wherever
    a checkpoint is (lio filter / evaluate / run; .onnx runs on ONNX Runtime), as are TorchScript .pt files of
    earlier lio versions.
    """
    from lio.zoo import resolve_checkpoint
    from network.export import export_onnx, export_program

    checkpoint = resolve_checkpoint(checkpoint)
    if out.suffix not in (".pt2", ".pt", ".onnx"):
        raise LioError("output must end in .pt2 (torch.export) or .onnx", path=out)
    if out.is_dir():
        raise LioError("is a folder; give the output file's name", path=out)
    if quantize is None:
        if calibration_data is not None:
            raise LioError("calibration data is only read with --quantize int8", field="--calibration-data")
        path = export_onnx(checkpoint, out) if out.suffix == ".onnx" else export_program(checkpoint, out)
        typer.echo(f"wrote {path}")
        return
    if out.suffix != ".onnx":
        raise LioError("--quantize int8 writes an ONNX model: the output must end in .onnx", path=out)
    if calibration_data is None:
        raise LioError("--quantize int8 needs --calibration-data DATA_DIR (windows to calibrate on)")
    cut: list[int] = []

    def windows(meta: dict[str, Any]) -> Any:
        w = _calibration_windows(checkpoint, meta, calibration_data, split, calibration_windows)
        cut.append(len(w))
        return w

    path = export_onnx(checkpoint, out, calibration=windows)
    typer.echo(f"wrote {path} (int8, calibrated on {cut[0]} windows of {calibration_data} split {split})")


@app.command()
def models(
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    pretrained: bool = typer.Option(
        False, "--pretrained", help="List the pretrained models that ship with lio (lio/pretrained/<name>/) instead."
    ),
) -> None:
    """List the model registry: names, parameters and MACs per 1 s window (200 samples).

    The names go into a training config's model.name (lio train ionext --set model.name=NAME). With
    --pretrained: the trained models that ship with lio, whose names work wherever a checkpoint path does
    (--checkpoint NAME); the filter configuration tuned for each (its filter.yaml) is then the default --config.
    """
    from network.registry import list_models

    if pretrained:
        from lio.zoo import list_pretrained

        rows = list_pretrained()
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
            return
        typer.echo(f"{'name':<12}{'model':<14}{'parameters':>12}{'rate':>8}{'window':>8}{'MB':>7}  description")
        for r in rows:
            typer.echo(
                f"{r['name']:<12}{r['model']:<14}{r['parameters']:>12,}{r['imu_rate_hz']:>8g}"
                f"{r['window_samples']:>8}{r['size_mb']:>7.2f}  {r['card']}"
            )
        return

    infos = list_models()
    if as_json:
        typer.echo(json.dumps([info.as_dict() for info in infos], indent=2))
        return
    typer.echo(f"{'name':<24}{'parameters':>14}{'MACs/window':>16}  description")
    for i in infos:
        typer.echo(f"{i.name:<24}{i.parameters:>14,}{i.macs_per_window:>16,}  {i.description}")


@app.command()
def configs(
    name: str | None = typer.Argument(
        None, metavar="[NAME|FOLDER]", help="A shipped configuration to print (small, tune/stance) or a folder to list."
    ),
) -> None:
    """List the configurations that ship with lio, or print one (to copy and edit: lio configs small > my.yaml).

    Wherever lio reads a YAML configuration (lio train CONFIG, --config, --space, a benchmark, an ablation,
    base: in a YAML), a shipped configuration's name may stand for a file.
    """
    from lio.resources import configs_dir, shipped_config, shipped_config_names

    path = None if name is None else shipped_config(name)
    if path is not None:
        typer.echo(path.read_text(), nl=False)
        return
    folder = "" if name is None else name.strip("/")
    if not (configs_dir() / folder).is_dir() or ".." in Path(folder).parts:
        known = ", ".join(n for n in shipped_config_names() if "/" not in n)
        raise LioError(
            f"no shipped configuration or folder {name!r} (top level: {known}; folders: benchmarks, models, tune)",
            field="NAME",
        )
    for n in shipped_config_names(folder):
        lines = (configs_dir() / f"{n}.yaml").read_text().splitlines()
        title = lines[0].lstrip("# ").strip() if lines and lines[0].startswith("#") else ""
        typer.echo(f"{n:<24}  {title[:90]}")


@app.command(name="filter")
def filter_cmd(
    seq_file: Path = typer.Argument(..., metavar="SEQ.h5", help="A canonical sequence (from lio convert or simulate)."),
    checkpoint: Path | None = typer.Option(
        None,
        "--checkpoint",
        metavar="CKPT",
        help=_CHECKPOINT_HELP,
    ),
    oracle: float | None = typer.Option(
        None, "--oracle", metavar="SIGMA", help="No network: ground-truth mean velocity + white noise of SIGMA m/s."
    ),
    methods: str | None = typer.Option(
        None,
        "--methods",
        help="Comma list of network, network_rts, ekf, network_ekf_att, smoother, "
        "smoother_fixed_lag [default: network,ekf,smoother; "
        "ekf,smoother with --oracle or "
        "without ground truth].",
    ),
    out: Path | None = typer.Option(None, "--out", help="New output folder [default: lio_filter_<name>]."),
    init: str = typer.Option(
        "gt",
        "--init",
        help="Filter start: gt (first ground-truth pose), static (levelling "
        "at rest, yaw 0) or device (levelling, yaw from device/q_xyzw).",
    ),
    config: Path | None = typer.Option(None, "--config", help=_FILTER_CONFIG_HELP),
    seed: int = typer.Option(0, help="Seed of the oracle's noise."),
    rerun: bool = typer.Option(
        False, "--rerun", help="Also write recording.rrd (IMU, trajectories, filter diagnostics) for the Rerun viewer."
    ),
    runtime: Runtime = typer.Option(Runtime.torch, "--runtime", help=_RUNTIME_HELP),
) -> None:
    """Run the estimators on one sequence: <method>.tum, metrics.json, trajectory.png (+ recording.rrd).

    Give --checkpoint or --oracle. network integrates the network's window velocities (the IONext paper's
    protocol); ekf propagates the IMU and uses the network's velocity + covariance as updates; smoother puts
    the same measurements in a gtsam graph; network_rts smooths the network's window velocities with a
    velocity Kalman filter + RTS smoother (no IMU). Without ground truth (use --init static) the trajectories
    are written but there are no metrics. metrics.json (also printed) holds ate_m, rte_m, ale_m per method.
    """
    from lio.pipeline import SourceSpec, filter_sequence

    chosen = [m.strip() for m in methods.split(",") if m.strip()] if methods else None
    report = filter_sequence(
        seq_file,
        out,
        source=SourceSpec(checkpoint, oracle, runtime.value),
        methods=chosen,
        init=init,
        config=config,
        seed=seed,
        rerun=rerun,
        log=lambda m: typer.echo(m, err=True),
    )
    if report.metrics is None:
        typer.echo(f"no ground truth in {seq_file}: trajectories written, no metrics", err=True)
    else:
        typer.echo(json.dumps(report.metrics, indent=2))
    typer.echo(f"outputs in {report.out}/", err=True)


@app.command(name="run")
def run_cmd(
    recording: Path = typer.Argument(
        ..., metavar="RECORDING", help="A raw recording (CSV file or folder, ROS bag, a data set's sequence) or a .h5."
    ),
    model: str = typer.Option(
        ..., "--model", metavar="NAME|CKPT", help="A pretrained model's name, or a .ckpt / .pt2 / .onnx file."
    ),
    fmt: Format | None = typer.Option(
        None,
        "--format",
        help="The recording's format [default: from the suffix: .csv/.txt/.zip csv, .bag/.db3/.mcap "
        "rosbag, .h5 canonical].",
    ),
    out: Path | None = typer.Option(None, "--out", help="New output folder [default: lio_run_<name>]."),
    config: Path | None = typer.Option(
        None, "--config", help="Filter settings [default: the pretrained model's filter.yaml]. " + _FILTER_CONFIG_HELP
    ),
    runtime: Runtime = typer.Option(Runtime.torch, "--runtime", help=_RUNTIME_HELP),
    preset: CsvPreset | None = typer.Option(None, "--preset", help="csv: a phone logger's export (see lio convert)."),
    mapping: Path | None = typer.Option(
        None, "--mapping", metavar="MAPPING.yaml", help="csv: the column mapping (lio convert csv --config)."
    ),
    imu_topic: str | None = typer.Option(None, "--imu-topic", help="rosbag: the sensor_msgs/Imu topic."),
    max_gap: float = typer.Option(5.0, "--max-gap", help="Refuse a raw IMU gap longer than this [s]."),
) -> None:
    """From your own recording to a trajectory: convert, start without ground truth, EKF and smoother.

    The recording is converted in memory at the model's IMU rate; the filter starts at rest (levelled, yaw 0;
    the device's yaw where the recording has the device's orientation) and runs the network in the loop
    with the model's filter settings. Writes ekf.tum, smoother.tum, trajectory.png, recording.rrd (rerun) and
    summary.json into a new folder and prints a summary: duration, path length, status, warnings.
    """
    from lio.run import run_recording

    options = {"preset": None if preset is None else preset.value, "config": mapping, "imu_topic": imu_topic}
    report = run_recording(
        recording,
        model,
        out,
        fmt=None if fmt is None else fmt.value,
        options=options,
        config=config,
        runtime=runtime.value,
        max_gap_s=max_gap,
        log=lambda m: typer.echo(m, err=True),
    )
    typer.echo("\n".join(report.summary_lines()))


@app.command()
def evaluate(
    data_dir: Path = typer.Argument(
        ...,
        metavar="DATA_DIR",
        help="Canonical data set folder with splits.json; every sequence of the split needs ground truth.",
    ),
    checkpoint: Path | None = typer.Option(
        None,
        "--checkpoint",
        metavar="CKPT",
        help=_CHECKPOINT_HELP,
    ),
    oracle: float | None = typer.Option(
        None, "--oracle", metavar="SIGMA", help="No network: ground-truth mean velocity + white noise of SIGMA m/s."
    ),
    split: str = typer.Option("test", "--split", help="Which list of splits.json (train, val or test)."),
    methods: str | None = typer.Option(
        None,
        "--methods",
        help="Comma list of network, network_rts, ekf, network_ekf_att, "
        "smoother, smoother_fixed_lag [default: "
        "network,ekf,smoother; ekf,smoother with --oracle].",
    ),
    out: Path = typer.Option(Path("lio_evaluate"), "--out", help="New output folder."),
    workers: int = typer.Option(2, "--workers", min=1, help="Parallel worker processes (one sequence each)."),
    init: str = typer.Option("gt", "--init", help="Filter start: gt, static or device (see lio filter --help)."),
    config: Path | None = typer.Option(None, "--config", help=_FILTER_CONFIG_HELP),
    seed: int = typer.Option(0, help="Seed of the oracle's noise (sequence i uses seed + i)."),
    runtime: Runtime = typer.Option(Runtime.torch, "--runtime", help=_RUNTIME_HELP),
) -> None:
    """Evaluate every sequence of a split with the chosen estimators.

    Writes summary.json (length-normalised ATE/RTE/ALE as plain ratios, plus per-sequence metres),
    summary.md (the paper's table, x100, also printed), cdf_ate.png, cdf_rte.png and
    sequences/<name>/<method>.tum. Give --checkpoint or --oracle.
    """
    from lio.evaluation import evaluate as run_eval
    from lio.pipeline import SourceSpec

    source, config = SourceSpec(checkpoint, oracle, runtime.value).resolved(config)
    chosen = [
        m.strip()
        for m in (methods or ("ekf,smoother" if source.is_oracle else "network,ekf,smoother")).split(",")
        if m.strip()
    ]
    run_eval(
        data_dir,
        out,
        split=split,
        methods=chosen,
        checkpoint=source.checkpoint,
        oracle_sigma_m_s=source.oracle_sigma_m_s,
        workers=workers,
        init=init,
        config=config,
        seed=seed,
        runtime=source.runtime,
    )
    typer.echo((out / "summary.md").read_text())
    typer.echo(f"outputs in {out}/: summary.json, summary.md, cdf_ate.png, cdf_rte.png, sequences/", err=True)


@app.command()
def calibrate(
    data_dir: Path = typer.Argument(
        ..., metavar="DATA_DIR", help="Canonical data set folder with splits.json; the split needs ground truth."
    ),
    checkpoint: Path = typer.Option(
        ...,
        "--checkpoint",
        metavar="CKPT",
        help=_CHECKPOINT_HELP,
    ),
    split: str = typer.Option("val", "--split", help="Which list of splits.json to fit on (train, val or test)."),
    out: Path | None = typer.Option(
        None, "--out", metavar="FILE.yaml", help="Write the network_calibration: section here (replaced if it exists)."
    ),
) -> None:
    """Fit the network's covariance calibration on a split: a per-axis variance scale and a sigma floor.

    Predicts the split's 1 s windows (ground-truth orientation, the paper's protocol), fits the per-axis
    scale s_k = mean(e_k^2 / sigma_k^2) (the Gaussian maximum likelihood) and, where it lowers the NLL, a
    sigma floor, and prints the NLL and the % of errors inside 1/2/3 sigma before and after (a Gaussian:
    68.3 / 95.4 / 99.7; 3d: the Mahalanobis distance against the chi-square(3) quantiles). --out writes a
    YAML with the network_calibration: section, to merge into (or pass as) the --config of lio filter /
    evaluate; every network estimator then uses the calibrated covariance.
    """
    from lio.evaluation import calibrate as run_calibration
    from lio.evaluation import calibration_table
    from lio.zoo import resolve_checkpoint

    checkpoint = resolve_checkpoint(checkpoint)
    fit = run_calibration(data_dir, checkpoint, split=split, out=out)
    cal = fit.calibration
    typer.echo(f"cov_scale {[round(s, 4) for s in cal.cov_scale]}, sigma_floor_m_s {cal.sigma_floor_m_s:.4g}")
    for what, diag in (("before", fit.before), ("after", fit.after)):
        typer.echo(f"\n{what}: " + "\n".join(calibration_table(diag.to_json())))
    if out is not None:
        typer.echo(f"wrote {out}", err=True)


def _echo_tune_report(report: TuningReport, objective: str) -> None:
    """Print the study's best trial, the base config's score, the selected trial and its values."""
    best, base, chosen = report.best, report.summary["baseline"], report.selected
    typer.echo(
        f"best: trial {best['number']} of {report.summary['complete_trials']}, {objective} = {best['value']:.6g}"
    )
    if base is not None:
        typer.echo(f"base config (trial {base['number']}): {objective} = {base['value']:.6g}")
    sel = report.summary["selection"]
    if sel["rule"] != "best":
        se = f", difference {sel['difference']:.3g} +- {sel['standard_error']:.3g}" if "standard_error" in sel else ""
        typer.echo(f"tuned.yaml: trial {chosen['number']} ({sel['why']}{se})")
    for path, value in chosen["params"].items():
        typer.echo(f"  {path}: {value:.6g}" if isinstance(value, float) else f"  {path}: {value}")
    typer.echo(f"outputs in {report.out}/: tuned.yaml, tuning.json, tuning.png", err=True)


@app.command()
def tune(
    data_dir: Path = typer.Argument(
        ...,
        metavar="DATA_DIR",
        help="Canonical data set folder with splits.json; the split's sequences need ground truth.",
    ),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", metavar="CKPT", help=_CHECKPOINT_HELP),
    oracle: float | None = typer.Option(
        None, "--oracle", metavar="SIGMA", help="No network: ground-truth mean velocity + white noise of SIGMA m/s."
    ),
    split: str = typer.Option(
        "val", "--split", help="The split the trials are scored on (train or val; see --allow-test)."
    ),
    trials: int = typer.Option(
        30, "--trials", min=1, help="Complete trials the study holds when done (a rerun adds more)."
    ),
    methods: str = typer.Option("ekf", "--methods", help="Comma list of the estimators tuned and scored together."),
    objective: str = typer.Option(
        "ate", "--objective", help="ate: length-normalised ATE; ate+rte: ATE + RTE (mean over the methods)."
    ),
    space: Path | None = typer.Option(
        None,
        "--space",
        help="Search space YAML (method -> list of {path, kind, low, high | choices}); replaces the lists of the "
        "methods it names in configs/tune/default.yaml.",
    ),
    config: Path | None = typer.Option(None, "--config", help="Base config (" + _FILTER_CONFIG_HELP + ")"),
    out: Path = typer.Option(Path("lio_tune"), "--out", help="Output folder: new, or an earlier run of this study."),
    workers: int = typer.Option(2, "--workers", min=1, help="Parallel worker processes (one sequence each)."),
    init: str = typer.Option("gt", "--init", help="Filter start: gt, static or device (see lio filter --help)."),
    seed: int = typer.Option(0, help="Seed of the sampler and of the oracle's noise (sequence i uses seed + i)."),
    storage: str | None = typer.Option(
        None,
        "--storage",
        metavar="URL",
        help="Shared optuna RDB storage (e.g. postgresql://host/db) for one study run from several machines "
        "[default: sqlite in OUT/study.db].",
    ),
    study_name: str | None = typer.Option(None, "--study-name", help="Study name in the storage [default: lio_tune]."),
    allow_test: bool = typer.Option(False, "--allow-test", help="Allow --split test (its score is then no test)."),
    select: str = typer.Option(
        "best",
        "--select",
        help="Which trial tuned.yaml takes: best, or one_se (the base config unless the best trial beats it by "
        "more than one standard error over the split's sequences).",
    ),
) -> None:
    """Search the estimators' settings (optuna, TPE) that minimise the normalised ATE on one split.

    Each trial sets values at the dotted config paths of the search space (default: configs/tune/default.yaml;
    e.g. ekf.imu.noise_scale, ekf.meas_cov_scale, ekf.update_rate_hz, ekf.gate_chi2, smoother.imu.noise_scale;
    any config field can be added by its path), runs the methods on every sequence of the split in parallel
    and scores sum(ATE) / sum(length); a diverged or failed run costs an error as long as its path. Trial 0
    is the base config. Writes OUT/tuned.yaml (the base config plus the selected trial's values, see
    --select: lio filter / evaluate --config tuned.yaml), tuning.json (every trial, the best, the baseline,
    the selection) and tuning.png. Rerunning the same
    command continues the study in OUT up to --trials. Tune on val, then report lio evaluate on test.
    """
    from lio.tuning import tune as run_tune
    from lio.zoo import resolve_model

    checkpoint, config = resolve_model(checkpoint, config)
    chosen = [m.strip() for m in methods.split(",") if m.strip()]
    report = run_tune(
        data_dir,
        out,
        methods=chosen,
        checkpoint=checkpoint,
        oracle_sigma_m_s=oracle,
        split=split,
        trials=trials,
        objective=objective,
        space=space,
        config=config,
        workers=workers,
        init=init,
        seed=seed,
        storage=storage,
        study_name=study_name,
        allow_test=allow_test,
        select=select,
        log=lambda m: typer.echo(m, err=True),
    )
    _echo_tune_report(report, objective)


@app.command()
def ablate(
    config: Path = typer.Argument(..., metavar="CONFIG.yaml", help="Experiment file (see configs/ablation.yaml)."),
    out: Path = typer.Option(Path("lio_ablate"), "--out", help="New output folder."),
) -> None:
    """Run an experiment's comparisons: every model variant x data set x estimator, in one table.

    The experiment file names data sets, methods (network, ekf, smoother, ...) and model variants
    (e.g. IONext, without AGU, without ADM, baselines): each variant takes a given checkpoint or is
    trained on the data set's train split (reused from runs_dir when an identical run exists), then
    evaluated as lio evaluate does. Writes ablation.json (length-normalised ATE/RTE/ALE, plain ratios),
    ablation.md (x100 table), radar_<dataset>.png and, with 3+ data sets, radar_ate/rte/ale.png
    (axes = data sets, the IONext paper's Fig. 6), and each evaluation under evaluate/.
    """
    from lio.ablation import run_ablation

    run_ablation(config, out, log=lambda m: typer.echo(m, err=True))
    typer.echo((out / "ablation.md").read_text())
    typer.echo(f"outputs in {out}/: ablation.json, ablation.md, radar_*.png, evaluate/", err=True)


@app.command()
def benchmark(
    name: str = typer.Argument(
        ...,
        metavar="NAME|FILE",
        help="A shipped benchmark (sim, pyshoe, euroc, tumvi; `lio configs benchmarks`) or a YAML.",
    ),
    out: Path | None = typer.Option(
        None, "--out", help="Working folder, kept between runs (data, runs, tuning) [default: lio_benchmark_<name>]."
    ),
    budget: str = typer.Option("small", "--budget", help="Training budget: small (2 CPU cores) or full."),
    data_root: Path | None = typer.Option(
        None, "--data-root", help="Folder holding the raw data sets [default: the benchmark's source path]."
    ),
) -> None:
    """Run a benchmark: prepare its data, train what is missing, tune the filter on val, evaluate on test.

    Every model of the benchmark is trained at the same budget (IONext against resnet_tlio), tuned with
    lio tune on the val split (or given a fixed filter configuration) and evaluated with lio evaluate on
    the test split. OUT/benchmark.json and benchmark.md hold the command, git commit, CPU, threads,
    budget, wall time per stage, date and per model and method the x100 and metre errors; OUT/pretrained/
    the benchmark's model as it would ship. `python tools/publish_benchmark.py OUT` (in a checkout) copies
    them into docs/results/ and lio/pretrained/.
    """
    from lio.benchmark import run_benchmark
    from lio.benchmark_config import BUDGETS
    from lio.benchmark_report import benchmark_table

    if budget not in BUDGETS:
        raise LioError(f"must be one of {', '.join(BUDGETS)}, got {budget!r}", field="--budget")
    result = run_benchmark(name, out, budget=budget, data_root=data_root, log=lambda m: typer.echo(m, err=True))
    typer.echo(benchmark_table(result))


@app.command()
def allan(
    seq_file: Path = typer.Argument(..., metavar="STATIC.h5", help="A canonical sequence recorded at rest."),
    out: Path | None = typer.Option(None, "--out", help="New output folder [default: lio_allan_<name>]."),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Also write allan.png."),
) -> None:
    """Allan deviation of a static recording: the sensor's noise model.

    Per axis the overlapping Allan deviation, the white-noise density (slope -1/2 line at tau = 1 s), the
    bias instability (flat minimum / 0.664) and the rate random walk (slope +1/2 line at tau = 3 s).
    Writes allan.yaml (the densities as ekf/smoother imu.noise: give it to lio filter --config),
    allan.json (curves and per-axis fits) and allan.png. Needs at least 90 s at rest.
    """
    from lio.allan import allan_fit, write_allan_files
    from lio.data.sequence import read_sequence
    from lio.outputs import atomic_output_dir, check_new_output_dir
    from lio.plots import allan_plot

    seq = read_sequence(seq_file)
    out = out if out is not None else Path(f"lio_allan_{seq.name}")
    check_new_output_dir(out)
    result = allan_fit(seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, seq.imu_rate_hz, name=seq.name)
    with atomic_output_dir(out) as tmp:
        write_allan_files(result, tmp)
        if plot:
            allan_plot(tmp / "allan.png", result)
    typer.echo(json.dumps({"imu_noise": result.noise(), **result.bias_instability()}, indent=2))
    typer.echo(f"outputs in {out}/", err=True)


@app.command()
def demo(
    out: Path = typer.Option(Path("lio_demo"), "--out", help="Output folder (replaced if it holds an earlier demo)."),
    seed: int = typer.Option(0, help="Seed of the simulated data set (training uses configs/demo.yaml's seed)."),
    sequences: int = typer.Option(60, "--sequences", min=3, help="Simulated walks (split 8:1:1 train/val/test)."),
    duration: float = typer.Option(30.0, "--duration", min=5.0, help="Length of each walk [s]."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Training epochs [default: configs/demo.yaml's]."),
    workers: int = typer.Option(2, "--workers", min=1, help="Parallel evaluation workers."),
) -> None:
    """The embedded default, end to end, no downloads (2-3 minutes on 2 idle CPU cores).

    Simulates a small pedestrian data set, trains a small IONext (velocity + covariance), runs the
    network alone, its IMU-free KF + RTS smoothing, the EKF with the network in the loop and the
    gtsam smoother (batch and fixed-lag) on the test split, and writes summary.md (ATE / RTE / ALE
    per 100 m), CDF plots, trajectory.png and a rerun recording (open with: rerun OUT/recording.rrd).
    """
    from lio.demo import run_demo

    run_demo(out, seed=seed, n_sequences=sequences, duration_s=duration, max_epochs=epochs, workers=workers)


class _Signals:
    """While installed, SIGINT and SIGTERM raise one :class:`KeyboardInterrupt`, so that every ``with``
    block's cleanup (partial output folders, worker processes) runs; signals after it are ignored while
    it does. An interrupt raised inside a callback that cannot pass it on (a weakref's, a ``__del__``:
    Python reports it as unraisable) is delivered again, in ordinary code."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._armed = True
        self._previous: dict[int, Any] = {}
        self._previous_hook: Any = None

    def __enter__(self) -> _Signals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
            self._previous_hook, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, handler in self._previous.items():
            if handler is not None:  # None: installed outside Python, cannot be put back
                signal.signal(sig, handler)
        if self._previous_hook is not None:
            sys.unraisablehook = self._previous_hook
        if self.received is not None:
            _clear_unhandled_interrupt()

    def _handle(self, signum: int, frame: object) -> None:
        if self.received is None:
            self.received = signum
        if self._armed:
            self._armed = False
            raise KeyboardInterrupt

    def _unraisable(self, unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and self.received is not None:
            import os
            import threading

            self._armed = True
            threading.Timer(0.01, os.kill, (os.getpid(), self.received)).start()
            return
        self._previous_hook(unraisable)

    def exit_code(self) -> int:
        """128 + the signal's number: 130 for Ctrl-C, 143 for SIGTERM."""
        import signal

        return 128 + int(self.received if self.received is not None else signal.SIGINT)


def _clear_unhandled_interrupt() -> None:
    """A KeyboardInterrupt that passed through code run by ``PyRun_String`` (extension modules do) leaves
    CPython's "unhandled KeyboardInterrupt" flag set, and CPython then ends the process by SIGINT instead
    of with our exit status; running any string through that API clears the flag."""
    import ctypes

    try:
        ctypes.pythonapi.PyRun_SimpleStringFlags(b"pass", None)
    except (AttributeError, OSError):  # pragma: no cover - not CPython
        pass


def main(argv: list[str] | None = None) -> None:
    """Console entry point: one line on stderr and exit 2 for bad input (including command-line
    usage errors: a missing argument, an unknown option, a value of the wrong type) and for the
    operating system's refusals (a file that cannot be read or written, a full disk, no memory);
    ``lio: interrupted`` and exit 130 on Ctrl-C, ``lio: terminated`` and exit 143 on SIGTERM."""
    try:  # recent typer vendors click; older ones (pyproject allows typer >= 0.12) depend on it
        from typer._click import exceptions as click_exceptions
    except ImportError:  # pragma: no cover
        from click import exceptions as click_exceptions  # type: ignore[no-redef]
    ClickException, UsageError = click_exceptions.ClickException, click_exceptions.UsageError
    NoArgsIsHelpError = getattr(click_exceptions, "NoArgsIsHelpError", ())  # () catches nothing (click < 8.2)

    signals = _Signals()
    try:
        with signals:
            rc = app(args=argv, prog_name="lio", standalone_mode=False)
    except NoArgsIsHelpError as exc:  # a bare `lio` or `lio CMD`: its help, as click would
        print(exc.ctx.get_help() if exc.ctx is not None else exc.format_message())
        sys.exit(0 if exc.ctx is not None and exc.ctx.parent is None else 2)
    except UsageError as exc:
        cmd = exc.ctx.command_path if exc.ctx is not None else "lio"
        print(f"lio: error: {exc.format_message()} (see: {cmd} --help)", file=sys.stderr)
        sys.exit(2)
    except ClickException as exc:
        print(f"lio: error: {exc.format_message()}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except LioError as exc:
        print(f"lio: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except OSError as exc:
        from lio.outputs import os_error_text

        print(f"lio: error: {os_error_text(exc)}", file=sys.stderr)
        sys.exit(2)
    except MemoryError:
        print("lio: error: out of memory", file=sys.stderr)
        sys.exit(2)
    except (KeyboardInterrupt, typer.Abort):
        rc = 130
    except SystemExit:  # Lightning ends an interrupted fit with sys.exit(1)
        if signals.received is None:
            raise
    if signals.received is not None or rc == 130:  # typer returns 130 for a KeyboardInterrupt
        code = signals.exit_code()
        print("lio: terminated" if code == 143 else "lio: interrupted", file=sys.stderr)
        sys.exit(code)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
