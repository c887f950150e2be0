"""Commands on data: ``lio convert``, ``simulate``, ``metrics``, ``allan`` and ``configs``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from lio.cli import choices
from lio.errors import LioError


def convert(
    fmt: choices.Format = typer.Argument(..., metavar="FORMAT", help="Source data set layout (see above)."),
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
    preset: choices.CsvPreset | None = typer.Option(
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


def simulate(
    out_dir: Path = typer.Argument(
        ..., metavar="OUT_DIR", help="New folder: sim_000.h5, sim_001.h5, ... and splits.json."
    ),
    sequences: int = typer.Option(10, "--sequences", "-n", min=1, help="Number of sequences."),
    duration: float = typer.Option(120.0, "--duration", min=2.0, help="Duration of each sequence [s]."),
    seed: int = typer.Option(0, help="Master seed; the output is deterministic per seed."),
    imu: choices.ImuGrade = typer.Option("phone", "--imu", help="IMU error model grade (ideal: no errors)."),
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
    align: choices.Align = typer.Option(
        "none",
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
    try:
        result = score_trajectory(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m, opts)
        if armse:
            result["armse_m"] = armse_2d_yaw_aligned(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
    except LioError as exc:  # the estimate's times or poses: name the TUM file, not the array
        if exc.path is not None or exc.field not in ("t_est", "p_est"):
            raise
        msg = str(exc).removeprefix(f"{exc.field}: ")
        raise LioError(msg, path=est, field="t" if exc.field == "t_est" else "x y z") from None
    typer.echo(json.dumps(result, indent=2))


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
        folders = ", ".join(sorted(p.name for p in configs_dir().iterdir() if p.is_dir() and any(p.glob("*.yaml"))))
        raise LioError(
            f"no shipped configuration or folder {name!r} (top level: {known}; folders: {folders})", field="NAME"
        )
    for n in shipped_config_names(folder):
        lines = (configs_dir() / f"{n}.yaml").read_text().splitlines()
        title = lines[0].lstrip("# ").strip() if lines and lines[0].startswith("#") else ""
        typer.echo(f"{n:<24}  {title[:90]}")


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
