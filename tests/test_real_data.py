"""The TLIO-family converters on REAL recordings: PyShoe foot-mounted Vicon trials and EuRoC MAV.

The data lives outside the repository, in ``../shared/data`` relative to the repo root (see its
README); every test skips when it is absent. Nothing is copied: sources are linked into
``tmp_path`` folders and the output goes there too.

Tolerances are set from measurements on these files (numbers in the comments).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EUROC_DIR, PYSHOE_DIR, convert_linked, need_real_data

from lio.data.converters import convert
from lio.data.sequence import read_sequence
from lio.geometry import interpolate_positions, interpolate_rotations

PYSHOE = PYSHOE_DIR
EUROC = EUROC_DIR
G = 9.81

#: two walking trials with sensor z down, one (2018-02-22) with sensor z up
PYSHOE_TRIALS = ("2017-11-22-11-22-03", "2017-11-22-11-35-59", "2018-02-22-10-08-52")
EUROC_SEQS = ("MH_03_medium", "V2_01_easy")


@pytest.fixture(scope="module")
def pyshoe_out(tmp_path_factory):
    return convert_linked(
        "pyshoe", [PYSHOE / f"{n}.mat" for n in PYSHOE_TRIALS], tmp_path_factory.mktemp("pyshoe_real")
    )


@pytest.fixture(scope="module")
def euroc_out(tmp_path_factory):
    return convert_linked("euroc", [EUROC / n for n in EUROC_SEQS], tmp_path_factory.mktemp("euroc_real"))


def _world_specific_force(seq):
    inside = seq.imu.t_s <= seq.gt.t_s[-1]
    r = interpolate_rotations(seq.imu.t_s[inside], seq.gt.t_s, seq.gt.q_wb_xyzw)
    return seq.imu.t_s[inside], r, r.apply(seq.imu.acc_m_s2[inside])


def _check_gravity(seq, tol_z=0.2, tol_xy=0.2):
    _, _, f_w = _world_specific_force(seq)
    mean = f_w.mean(axis=0)
    assert abs(mean[2] - G) < tol_z, mean
    assert np.hypot(mean[0], mean[1]) < tol_xy, mean


# ----------------------------------------------------------------------------- PyShoe


@pytest.mark.parametrize("trial", PYSHOE_TRIALS)
def test_pyshoe_gravity_aligned_imu(pyshoe_out, trial):
    """R_wb acc averages +g up: measured z 9.784 / 9.772 / 9.799, horizontal <= 0.03 m/s^2."""
    seq = read_sequence(pyshoe_out / f"{trial}.h5")
    assert seq.imu_rate_hz == 200.0 and "estimated, not measured" in seq.attrs["orientation_source"]
    _check_gravity(seq, tol_z=0.1, tol_xy=0.1)
    # the body frame reads +g up at rest whichever way the sensor was mounted
    c = seq.attrs["sensor_to_body"]
    assert c[2][2] == (1.0 if trial.startswith("2018-02-22") else -1.0)
    assert seq.attrs["tilt_at_rest_median_deg"] < 2.0


@pytest.mark.parametrize("trial", PYSHOE_TRIALS)
def test_pyshoe_yaw_fit_reproduces_vicon_strides(pyshoe_out, trial):
    """Independent re-check of the yaw fit from the written file alone (+ the trial's ZV labels).

    Integrate R_wb acc - g over every swing between zero-velocity periods (ZUPT, linear de-drift)
    with the canonical 200 Hz IMU and the written gt/q, and compare the horizontal displacement
    with gt/p over the same interval. Measured: 2.1 / 2.5 / 5.2 cm RMS per stride, i.e. 1.7 % /
    1.8 % / 13 % relative (the last trial has short shuffling strides of ~0.35 m). The
    converter's own figures (``yaw_fit_rms_m``) agree.
    """
    import scipy.io

    seq = read_sequence(pyshoe_out / f"{trial}.h5")
    a = seq.attrs
    assert a["yaw_fit_reliable"] and a["yaw_fit_strides"] >= 15
    assert a["yaw_fit_rel_rms"] < 0.2 and a["yaw_fit_angle_rms_deg"] < 5.0
    # without the Vicon mirror the same fit is far worse (the frame is left-handed)
    assert a["yaw_fit_rms_unmirrored_m"] > 5 * a["yaw_fit_rms_m"]

    m = scipy.io.loadmat(PYSHOE / f"{trial}.mat")
    ts = m["ts"].ravel()
    zv_raw = m[f"zv_{a['pyshoe_best_detector']}_opt"].ravel() > 0
    t, r, f_w = _world_specific_force(seq)
    zv = zv_raw[np.clip(np.searchsorted(ts, t), 0, len(ts) - 1)]
    p = interpolate_positions(t, seq.gt.t_s, seq.gt.p_w_m)
    a_w = f_w - np.array([0.0, 0.0, np.median(np.linalg.norm(seq.imu.acc_m_s2[: len(t)][zv], axis=1))])
    edges = np.diff(zv.astype(int))
    starts, stops = np.nonzero(edges == -1)[0], np.nonzero(edges == 1)[0] + 1  # swing = (start, stop)
    d_imu, d_ref = [], []
    for s in starts:
        later = stops[stops > s]
        if not later.size:
            break
        e = later[0]
        if not 40 <= e - s <= 600:  # 0.2-3 s swings (shorter gaps are label flicker)
            continue
        v = np.vstack([np.zeros(3), np.cumsum(a_w[s:e] / 200.0, axis=0)])
        v -= np.outer(np.linspace(0.0, 1.0, len(v)), v[-1])
        d_imu.append(np.sum(0.5 * (v[1:] + v[:-1]) / 200.0, axis=0)[:2])
        d_ref.append((p[e] - p[s])[:2])
    d_imu, d_ref = np.array(d_imu), np.array(d_ref)
    assert len(d_imu) >= 15
    rms = np.sqrt(np.mean(np.sum((d_imu - d_ref) ** 2, axis=1)))
    rel = rms / np.sqrt(np.mean(np.sum(d_ref**2, axis=1)))
    assert rms < 0.08 and rel < 0.2, (rms, rel)
    # headings agree stride by stride (no constant yaw left over)
    ang = np.angle(np.exp(1j * (np.arctan2(d_ref[:, 1], d_ref[:, 0]) - np.arctan2(d_imu[:, 1], d_imu[:, 0]))))
    long = np.linalg.norm(d_ref, axis=1) > 0.2
    assert abs(np.degrees(np.mean(ang[long]))) < 2.0


@pytest.mark.parametrize("trial", PYSHOE_TRIALS[:1])
def test_pyshoe_published_reference_kept(pyshoe_out, trial):
    a = read_sequence(pyshoe_out / f"{trial}.h5").attrs
    err = a["pyshoe_trial_error_m"]
    assert set(err) == {"shoe", "ared", "amvd", "mbgtd", "vicon"} and a["pyshoe_best_detector"] == "shoe"
    assert a["pyshoe_best_error_m"] == pytest.approx(min(err.values()))


# ----------------------------------------------------------------------------- EuRoC


@pytest.mark.parametrize("name", EUROC_SEQS)
def test_euroc_gravity_and_derived_velocity(euroc_out, name):
    """z-up world: R_wb acc averages 9.765 / 9.761 on z, 0.08 / 0.14 horizontally.

    The derived velocity (8-column ground truth at EuRoC's own 200 Hz) agrees with the IMU: over 1 s
    windows, the integrated R_wb acc - g matches the change of gt/v once the constant accelerometer
    bias is removed.
    """
    seq = read_sequence(euroc_out / f"{name}.h5")
    assert seq.attrs["gt_columns"] == 8 and "derived" in seq.attrs["gt_velocity_source"]
    assert abs(seq.attrs["gt_rate_hz"] - 200.0) < 1.0
    _check_gravity(seq, tol_z=0.2, tol_xy=0.2)
    t, _, f_w = _world_specific_force(seq)
    a_w = f_w - np.array([0.0, 0.0, G])
    v = interpolate_positions(t, seq.gt.t_s, seq.gt.v_w_m_s)
    n = 200
    k = np.arange(0, len(t) - n, 50)
    c = np.vstack([np.zeros(3), np.cumsum(0.5 * (a_w[1:] + a_w[:-1]) / 200.0, axis=0)])
    err = (c[k + n] - c[k]) - (v[k + n] - v[k])
    err -= err.mean(axis=0)
    rms = np.sqrt(np.mean(np.sum(err**2, axis=1)))
    assert rms < 0.25, rms
    # a wrong sign or a 20 Hz -> 200 Hz time-scale slip would be far off
    speed = np.sqrt(np.mean(np.sum(v**2, axis=1)))
    assert speed > 0.3


# ----------------------------------------------------------------------------- metrics


def test_ground_truth_scores_zero_against_itself(pyshoe_out, euroc_out):
    metrics = pytest.importorskip("lio.metrics")
    for f in [pyshoe_out / f"{PYSHOE_TRIALS[0]}.h5", euroc_out / f"{EUROC_SEQS[0]}.h5"]:
        seq = read_sequence(f)
        res = metrics.score_trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.t_s, seq.gt.p_w_m, metrics.MetricOptions())
        for key in ("ate_m", "rte_m", "ale_m"):
            assert res[key] == pytest.approx(0.0, abs=1e-9), (f.name, key, res[key])


# ----------------------------------------------------------------------------- whole data sets (slow)


@pytest.mark.slow
def test_euroc_all_sequences(tmp_path):
    need_real_data(EUROC)
    out = convert("euroc", EUROC, tmp_path / "out", progress=False)
    names = sorted(p.stem for p in out.glob("*.h5"))
    assert names == sorted(p.name for p in EUROC.iterdir() if (p / "mav0").is_dir())
    for n in names:
        _check_gravity(read_sequence(out / f"{n}.h5"), tol_z=0.2, tol_xy=0.4)  # V1_01: 0.30 horizontally
    assert "gt_orientation_warning" in read_sequence(out / "V1_01_easy.h5").attrs


@pytest.mark.slow
def test_pyshoe_all_trials(tmp_path):
    need_real_data(PYSHOE)
    out = convert("pyshoe", PYSHOE, tmp_path / "out", progress=False)
    seqs = [read_sequence(p) for p in sorted(out.glob("*.h5"))]
    assert len(seqs) == len(list(PYSHOE.glob("*.mat")))
    rel = np.array([s.attrs["yaw_fit_rel_rms"] for s in seqs if s.attrs["yaw_fit_reliable"]])
    assert np.median(rel) < 0.06  # measured 0.039 on the 39 trials that validate today
    assert sum(not s.attrs["yaw_fit_reliable"] for s in seqs) <= 1  # 2018-02-09-11-16-53 barely moves


def test_gravity_aligned_windows_on_real_data(pyshoe_out, euroc_out):
    """The learning windows themselves (network frame): mean specific force ~ +g on z."""
    from lio.data.windows import WindowDataset

    # PyShoe's orientation is estimated (Madgwick): a ~2 deg pitch error leaves ~0.33 m/s^2 along the foot's
    # heading, which cancels in the world frame (walking back and forth) but not in the heading frame
    for out, tol_xy in ((pyshoe_out, 0.5), (euroc_out, 0.3)):
        ds = WindowDataset(sorted(out.glob("*.h5")), cache_dir=out.parent / "cache")
        b = ds.__getitems__(np.arange(0, len(ds), 5))
        acc_mean = b["imu"][:, 3:, :].mean(axis=(0, 2))
        assert abs(acc_mean[2] - G) < 0.2 and np.hypot(acc_mean[0], acc_mean[1]) < tol_xy, (out, acc_mean)
        assert np.all(np.isfinite(b["v_mean"]))
