"""TUM trajectory I/O and velocity integration (lio.trajectory)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.errors import LioError
from lio.trajectory import Trajectory, integrate_velocity, read_tum, write_tum


def _random_traj(n: int = 50, t0: float = 1.6e9, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = t0 + np.cumsum(rng.uniform(0.005, 0.02, n))
    p = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    q = Rotation.random(n, random_state=seed).as_quat()
    return Trajectory(t, p, q)


def _write(path, text: str):
    path.write_text(text)
    return path


ROW = "0.0 1 2 3 0 0 0 1\n"


def test_round_trip_keeps_ns_time_and_nm_position(tmp_path):
    traj = _random_traj()
    out = write_tum(tmp_path / "sub" / "est.tum", traj)
    assert out == tmp_path / "sub" / "est.tum"
    assert [p.name for p in out.parent.iterdir()] == ["est.tum"]  # no temp file left behind
    back = read_tum(out)
    # float64 at 1.6e9 s resolves 2.4e-7 s; %.9f adds rounding below that.
    np.testing.assert_allclose(back.t_s, traj.t_s, rtol=0, atol=5e-7)
    np.testing.assert_allclose(back.p_w_m, traj.p_w_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.q_wb_xyzw, traj.q_wb_xyzw, rtol=0, atol=2e-9)
    assert out.read_text().startswith("# t x y z qx qy qz qw\n")


def test_write_replaces_an_existing_file(tmp_path):
    path = _write(tmp_path / "est.tum", "junk\n")
    write_tum(path, Trajectory(np.array([0.0, 1.0]), np.zeros((2, 3))))
    back = read_tum(path)
    assert len(back) == 2
    np.testing.assert_array_equal(back.q_wb_xyzw, np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)))  # identity default


def test_evo_reads_what_we_write(tmp_path):
    from evo.tools import file_interface

    traj = _random_traj(t0=10.0)
    path = write_tum(tmp_path / "est.tum", traj)
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(evo_traj.timestamps, traj.t_s, atol=1e-9)
    np.testing.assert_allclose(evo_traj.positions_xyz, traj.p_w_m, atol=1e-9)
    np.testing.assert_allclose(evo_traj.orientations_quat_wxyz[:, [1, 2, 3, 0]], traj.q_wb_xyzw, atol=2e-9)


def test_comments_blank_lines_and_quaternion_normalisation(tmp_path):
    path = _write(tmp_path / "c.tum", "# header\n\n0.0 1 2 3 0 0 0 1.001\n  # note\n0.5 4 5 6 0 0 0 1\n")
    traj = read_tum(path)
    np.testing.assert_array_equal(traj.t_s, [0.0, 0.5])
    np.testing.assert_array_equal(traj.p_w_m, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(np.linalg.norm(traj.q_wb_xyzw, axis=1), 1.0)


@pytest.mark.parametrize(
    "text, needle",
    [
        (ROW + "1.0 1 2 3 0 0 1\n", "line 2 has 7 columns"),
        ("1 2 3 4\n2 3 4 5\n", "line 1 has 4 columns"),
        ("# c\n" + ROW + "1.0 1 x 3 0 0 0 1\n", "line 3 is not numeric"),
        (ROW + "1.0 1 nan 3 0 0 0 1\n", "line 2 holds NaN"),
        (ROW + "1.0 1 2 inf 0 0 0 1\n", "line 2 holds NaN or Inf"),
        (ROW + "# c\n1.0 1 2 3 0 0 0 1\n0.5 1 2 3 0 0 0 1\n", "line 4: time goes back"),
        (ROW + ROW, "line 2: time repeats"),
        (ROW + "1.0 1 2 3 0 0 0 0\n", "line 2: quaternion"),
        ("0,1,2,3,0,0,0,1\n", "line 1 has 1 columns"),
        ("", "empty"),
        ("# only a comment\n", "empty"),
    ],
)
def test_bad_files_raise_lio_error_naming_file_and_line(tmp_path, text, needle):
    path = _write(tmp_path / "bad.tum", text)
    with pytest.raises(LioError) as exc:
        read_tum(path)
    assert str(path) in str(exc.value)
    assert needle in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(LioError, match="no such file") as exc:
        read_tum(tmp_path / "nope.tum")
    assert str(tmp_path / "nope.tum") in str(exc.value)


def test_write_refuses_bad_trajectories_and_leaves_nothing(tmp_path):
    path = tmp_path / "x.tum"
    with pytest.raises(LioError, match="non-monotonic") as exc:
        write_tum(path, Trajectory(np.array([1.0, 0.5]), np.zeros((2, 3))))
    assert str(path) in str(exc.value)
    with pytest.raises(LioError, match="non-finite"):
        write_tum(path, Trajectory(np.array([0.0, 1.0]), np.array([[0, 0, 0], [np.nan, 0, 0]])))
    assert list(tmp_path.iterdir()) == []


def test_trajectory_checks_shapes():
    with pytest.raises(LioError, match="p_w_m"):
        Trajectory(np.zeros(3), np.zeros((2, 3)))
    with pytest.raises(LioError, match="q_wb_xyzw"):
        Trajectory(np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))


def test_integrate_constant_velocity_is_exact_for_both_schemes():
    t = np.linspace(0.0, 10.0, 101)
    v = np.tile([1.0, -2.0, 0.5], (101, 1))
    for scheme in ("hold", "trapezoid"):
        traj = integrate_velocity(t, v, [1.0, 2.0, 3.0], scheme=scheme)
        np.testing.assert_allclose(traj.p_w_m, [1.0, 2.0, 3.0] + t[:, None] * v, atol=1e-12)
        np.testing.assert_array_equal(traj.t_s, t)
        np.testing.assert_array_equal(traj.q_wb_xyzw[:, 3], 1.0)


def test_hold_is_exact_for_mean_velocity_windows():
    # p(t) = sin(t): v_k = (p(t_k) - p(t_k - T)) / T stamped at the window end, stride T.
    T = 0.5
    t = np.arange(1, 41) * T
    p_true = np.stack([np.sin(t), np.cos(t), t**2], axis=1)
    p_prev = np.stack([np.sin(t - T), np.cos(t - T), (t - T) ** 2], axis=1)
    traj = integrate_velocity(t, (p_true - p_prev) / T, p_prev[0], t0_s=0.0, scheme="hold")
    assert len(traj) == 41 and traj.t_s[0] == 0.0
    np.testing.assert_allclose(traj.p_w_m[1:], p_true, atol=1e-12)


def test_trapezoid_is_exact_for_linear_velocity():
    t = np.linspace(0.0, 4.0, 9)
    v = np.stack([2.0 * t, np.zeros_like(t), -t], axis=1)  # a = (2, 0, -1)
    traj = integrate_velocity(t, v, np.zeros(3))  # trapezoid is the default
    np.testing.assert_allclose(traj.p_w_m, np.stack([t**2, 0 * t, -0.5 * t**2], axis=1), atol=1e-12)


def test_integrate_velocity_rejects_bad_input():
    t = np.array([0.0, 1.0, 2.0])
    with pytest.raises(LioError, match="v_w_m_s"):
        integrate_velocity(t, np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(LioError, match="t0_s"):
        integrate_velocity(t, np.zeros((3, 3)), np.zeros(3), t0_s=0.5)
    with pytest.raises(LioError, match="non-monotonic"):
        integrate_velocity(t[::-1], np.zeros((3, 3)), np.zeros(3))
    with pytest.raises(LioError, match="scheme"):
        integrate_velocity(t, np.zeros((3, 3)), np.zeros(3), scheme="euler")


def test_trapezoid_is_second_order_for_point_velocities_hold_first_order():
    """v_k = p'(t_k) at 20 Hz: trapezoid error ~ dt^2, hold (a half-step lag) ~ dt."""
    t = np.arange(400) * 0.05
    p = np.stack([np.sin(t), 0.5 * np.cos(2 * t), 0.1 * t], axis=1)
    v = np.stack([np.cos(t), -np.sin(2 * t), 0.1 + 0 * t], axis=1)
    err = {s: np.abs(integrate_velocity(t, v, p[0], scheme=s).p_w_m - p).max() for s in ("hold", "trapezoid")}
    assert err["trapezoid"] < 1e-3 < 2e-2 < err["hold"]
