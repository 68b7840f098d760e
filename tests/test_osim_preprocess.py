import math
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.signal  # noqa: E402

from jaxbio import osim_preprocess as op  # noqa: E402
from jaxbio.io.opensim_files import Table, read_table, write_table  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
HAMNER = DATA / "opensim_hamner2010_running"
IK_MOT = HAMNER / "outputReference" / "ResultsIK" / "subject02_running_ik.mot"
ID_STO = HAMNER / "produced_opensim46" / "subject02_running_ID.sto"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


def _osim():
    osim = pytest.importorskip("opensim")
    osim.Logger.setLevelString("error")
    return osim


def _signal(n=80, dt=1.0 / 64.0, ncol=3, seed=0):
    """Smooth test signals on exactly uniform times (dt a power of two)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    f = rng.uniform(0.5, 6.0, size=ncol)
    ph = rng.uniform(0, 2 * np.pi, size=ncol)
    x = np.sin(2 * np.pi * f * t[:, None] + ph) + 0.3 * t[:, None] ** 2
    return t, x


# --- oracle helpers ---------------------------------------------------------------------------


def _storage(osim, tmp_path, t, x, name="s.sto"):
    labels = tuple(f"c{j}" for j in range(x.shape[1]))
    path = write_table(tmp_path / name, Table(labels, x, t), precision=17)
    return osim.Storage(str(path))


def _storage_arrays(osim, s):
    ta = osim.ArrayDouble()
    s.getTimeColumn(ta)
    t = np.array([ta.get(i) for i in range(ta.getSize())])
    cols = []
    for j in range(s.getColumnLabels().getSize() - 1):
        a = osim.ArrayDouble()
        s.getDataColumn(j, a)
        cols.append([a.get(i) for i in range(a.getSize())])
    return t, np.array(cols).T


def _gcv_eval(osim, spline_set, j, times):
    """Value, first and second derivative of spline j of an OpenSim GCVSplineSet."""
    f = spline_set.get(j)
    # plain lists: SWIG converts them whichever module's StdVectorInt type is registered last
    d1 = [0]
    d2 = [0, 0]
    out = []
    for x in times:
        v = osim.Vector(1, float(x))
        out.append([f.calcValue(v), f.calcDerivative(d1, v), f.calcDerivative(d2, v)])
    return np.array(out)


def _gcv_from_arrays(osim, t, x, degree):
    table = osim.TimeSeriesTable()
    # a plain tuple: SWIG converts it; `osim.StdVectorString` is one of several duplicated
    # classes (simbody, moco...) that the table sometimes rejects depending on import order
    table.setColumnLabels(tuple(f"c{j}" for j in range(x.shape[1])))
    for i in range(t.shape[0]):
        row = osim.RowVector(x.shape[1], 0.0)
        for j in range(x.shape[1]):
            row[j] = float(x[i, j])
        table.appendRow(float(t[i]), row)
    return osim.GCVSplineSet(table, (), degree, 0.0)


def _rel(a, b):
    """Largest error relative to the largest magnitude of the reference, column by column."""
    scale = np.maximum(np.abs(b).max(axis=0), 1e-300)
    return float(np.max(np.abs(a - b).max(axis=0) / scale))


# --- padding ----------------------------------------------------------------------------------


def test_pad_reflects_and_negates_about_the_ends():
    t = np.array([0.0, 0.1, 0.25, 0.4, 0.6])
    x = np.array([1.0, 3.0, 2.0, 5.0, 4.0])
    tp, xp = op.pad_like_opensim(t, x, 2)
    np.testing.assert_allclose(xp, [2 - 2.0, 2 - 3.0, 1, 3, 2, 5, 4, 8 - 5.0, 8 - 2.0])
    np.testing.assert_allclose(tp, [-0.25, -0.1, 0, 0.1, 0.25, 0.4, 0.6, 0.8, 0.95])


def test_pad_continues_straight_lines_exactly():
    t, _ = _signal(n=21)
    x = 2.0 - 3.0 * t
    tp, xp = op.pad_like_opensim(t, x, 10)
    np.testing.assert_allclose(xp, 2.0 - 3.0 * tp, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.diff(tp), t[1] - t[0], rtol=1e-12)


def test_pad_rejects_too_long_pads():
    with pytest.raises(ValueError, match=r"`npad` must be an integer in \[0, n - 1\]"):
        op.pad_like_opensim(np.arange(4.0), np.arange(4.0), 4)


@pytest.mark.oracle
def test_pad_matches_opensim_storage_pad(tmp_path):
    osim = _osim()
    t, x = _signal(n=41)
    s = _storage(osim, tmp_path, t, x)
    s.pad(20)
    ts, xs = _storage_arrays(osim, s)
    tp, xp = op.pad_like_opensim(t, x, 20)
    np.testing.assert_array_equal(tp, ts)
    np.testing.assert_array_equal(xp, xs)


# --- the IIR filter ---------------------------------------------------------------------------


def test_iir_coefficients_are_the_third_order_butterworth():
    dt, fc = 1.0 / 100.0, 12.0
    b, a = op._butterworth3_coefficients(dt, fc)
    w, h = scipy.signal.freqz(b, a, worN=256)
    wa = math.tan(math.pi * fc * dt)
    want = 1.0 / (1.0 + (np.tan(w / 2) / wa) ** 6)  # bilinear Butterworth, |H|^2
    np.testing.assert_allclose(np.abs(h) ** 2, want, rtol=1e-10, atol=1e-13)
    ref_b, ref_a = scipy.signal.butter(3, fc, fs=1.0 / dt)
    np.testing.assert_allclose(b, ref_b, rtol=1e-12)
    np.testing.assert_allclose(a, ref_a, rtol=1e-12, atol=1e-14)


def test_iir_two_passes_halve_a_sine_at_the_cutoff_and_keep_constants():
    dt, fc = 1.0 / 200.0, 10.0
    t = np.arange(2000) * dt
    y = op.lowpass_iir_like_opensim(np.sin(2 * np.pi * fc * t), dt, fc)
    mid = slice(500, 1500)
    amp = np.max(np.abs(y[mid]))
    assert amp == pytest.approx(0.5, rel=2e-3)
    c = op.lowpass_iir_like_opensim(np.full(50, 3.25), dt, fc)
    np.testing.assert_allclose(c, 3.25, rtol=1e-13)


def test_iir_first_three_samples_start_each_pass():
    dt, fc = 0.01, 8.0
    x = np.random.default_rng(2).normal(size=30)
    b, a = op._butterworth3_coefficients(dt, fc)

    def one(s):
        f = s.copy()
        for i in range(3, len(s)):
            f[i] = b @ s[i - 3 : i + 1][::-1] - a[1:] @ f[i - 3 : i][::-1]
        return f

    want = one(one(x)[::-1])[::-1]
    np.testing.assert_allclose(op.lowpass_iir_like_opensim(x, dt, fc), want, rtol=1e-13)


def test_iir_clamps_cutoff_above_nyquist():
    x = np.random.default_rng(5).normal(size=(40, 2))
    np.testing.assert_array_equal(
        op.lowpass_iir_like_opensim(x, 0.01, 80.0), op.lowpass_iir_like_opensim(x, 0.01, 49.0)
    )


@pytest.mark.parametrize(
    ("x", "dt", "fc", "match"),
    [
        (np.array([1.0, np.nan, 2.0, 3.0, 4.0]), 0.01, 5.0, "NaN"),
        (np.arange(3.0), 0.01, 5.0, "at least 4"),
        (np.arange(6.0), 0.0, 5.0, "`dt`"),
        (np.arange(6.0), 0.01, -1.0, "`cutoff`"),
    ],
)
def test_iir_bad_input(x, dt, fc, match):
    with pytest.raises(ValueError, match=match):
        op.lowpass_iir_like_opensim(x, dt, fc)


@pytest.mark.oracle
def test_iir_matches_opensim_lowpass_on_uniform_data(tmp_path):
    osim = _osim()
    t, x = _signal(n=120)
    s = _storage(osim, tmp_path, t, x)
    s.lowpassIIR(6.0)
    ts, xs = _storage_arrays(osim, s)
    np.testing.assert_array_equal(ts, t)  # exactly uniform: no resampling
    assert _rel(op.lowpass_iir_like_opensim(x, t[1] - t[0], 6.0), xs) < 1e-13


# --- natural splines --------------------------------------------------------------------------


def test_natural_quintic_interpolates_and_reproduces_quadratics():
    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 2, size=15))
    x = 1.5 - 0.5 * t + 2.0 * t**2
    s = op.NaturalSpline(t, x, degree=5)
    tq = np.linspace(-0.5, 2.6, 50)  # outside too: the quadratic continuation is exact
    np.testing.assert_allclose(s(tq), 1.5 - 0.5 * tq + 2.0 * tq**2, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(s(tq, 1), -0.5 + 4.0 * tq, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s(tq, 2), 4.0, rtol=1e-8)
    np.testing.assert_allclose(s(tq, 3), 0.0, atol=1e-6)
    y = np.sin(3 * t)
    np.testing.assert_allclose(op.NaturalSpline(t, y)(t), y, rtol=0, atol=1e-13)


def test_natural_quintic_end_conditions():
    t = np.linspace(0, 1, 9)
    s = op.NaturalSpline(t, np.cos(4 * t) + t**3, degree=5)
    for end in (t[0], t[-1]):
        assert abs(float(s(end, 3))) < 1e-8 and abs(float(s(end, 4))) < 1e-7
    assert abs(float(s(0.5, 3))) > 1.0


def test_quintic_spline_derivatives_shapes():
    t, x = _signal(n=30, ncol=4)
    q, qd, qdd = op.quintic_spline_derivatives(t, x)
    assert q.shape == qd.shape == qdd.shape == x.shape
    q1, _, _ = op.quintic_spline_derivatives(t, x[:, 0], t_eval=np.array([0.1, 0.2]))
    assert q1.shape == (2,)


def test_natural_spline_bad_input():
    with pytest.raises(ValueError, match="at least 6 samples"):
        op.NaturalSpline(np.arange(5.0), np.arange(5.0), degree=5)
    with pytest.raises(ValueError, match="strictly increasing"):
        op.NaturalSpline(np.array([0, 1, 1, 2, 3, 4.0]), np.arange(6.0))
    with pytest.raises(ValueError, match="`degree`"):
        op.NaturalSpline(np.arange(8.0), np.arange(8.0), degree=4)
    with pytest.raises(ValueError, match="NaN"):
        op.NaturalSpline(np.arange(8.0), np.r_[np.arange(7.0), np.nan])


@pytest.mark.oracle
@pytest.mark.parametrize("degree", [3, 5])
def test_natural_spline_matches_opensim_gcvspline(degree):
    osim = _osim()
    rng = np.random.default_rng(degree)
    t = np.cumsum(rng.uniform(0.01, 0.03, size=40))
    x = np.column_stack([np.sin(7 * t), t**3 - t, rng.normal(size=40)])
    gcv = _gcv_from_arrays(osim, t, x, degree)
    tq = np.concatenate([np.linspace(t[0] - 0.05, t[-1] + 0.05, 61), t[::3]])
    ours = op.NaturalSpline(t, x, degree=degree)
    for j in range(x.shape[1]):
        ref = _gcv_eval(osim, gcv, j, tq)
        mine = np.column_stack([ours(tq, k)[:, j] for k in range(3)])
        assert _rel(mine, ref) < 1e-9, j


@pytest.mark.oracle
def test_interpolate_like_opensim_matches_cubic_gcvspline():
    osim = _osim()
    rng = np.random.default_rng(11)
    t = np.arange(30) / 60.0
    x = rng.normal(size=(30, 3)).cumsum(axis=0)
    gcv = _gcv_from_arrays(osim, t, x, 3)
    tq = np.linspace(-0.02, 0.5, 37)
    got = op.interpolate_like_opensim(t, x, tq)
    for j in range(3):
        assert _rel(got[:, j : j + 1], _gcv_eval(osim, gcv, j, tq)[:, :1]) < 1e-12


def test_interpolate_like_opensim_few_samples():
    t = np.array([0.0, 1.0])
    x = np.array([[1.0, 2.0], [3.0, 6.0]])
    np.testing.assert_allclose(op.interpolate_like_opensim(t, x, [0.5, 2.0]), [[2, 4], [5, 10]])
    one = op.interpolate_like_opensim(t[:1], x[:1], np.array([0.3, 7.0]))
    np.testing.assert_array_equal(one, [[1, 2], [1, 2]])


# --- the whole OpenSim pipeline ---------------------------------------------------------------


def test_prepare_coordinates_recovers_analytic_derivatives():
    t = np.arange(400) / 200.0
    w = 2 * np.pi * 1.5
    q = np.column_stack([np.sin(w * t), 0.2 * t**2])
    mid = slice(40, 360)
    x, xd, xdd = op.prepare_coordinates(t, q)  # no filter: interpolating quintic
    np.testing.assert_allclose(xd[mid, 0], w * np.cos(w * t[mid]), rtol=0, atol=1e-8)
    np.testing.assert_allclose(xdd[mid, 0], -(w**2) * np.sin(w * t[mid]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(xdd[:, 1], 0.4, rtol=1e-8)
    x, xd, xdd = op.prepare_coordinates(t, q, cutoff_hz=15.0)  # 1.5 Hz passes a 15 Hz filter
    np.testing.assert_allclose(xd[mid, 0], w * np.cos(w * t[mid]), rtol=0, atol=2e-3 * w)
    f, fd, fdd = op.prepare_coordinates(t, q, cutoff_hz=15.0, method="butterworth_fd")
    np.testing.assert_allclose(fd[mid, 0], w * np.cos(w * t[mid]), rtol=0, atol=2e-3 * w)
    np.testing.assert_allclose(fdd[mid, 1], 0.4, rtol=1e-3)


def test_prepare_coordinates_bad_input():
    t = np.arange(20) / 100.0
    q = np.sin(t)
    with pytest.raises(ValueError, match="`method`"):
        op.prepare_coordinates(t, q, method="spline")
    with pytest.raises(ValueError, match="only supported by method 'opensim'"):
        op.prepare_coordinates(t, q, 6.0, method="butterworth_fd", times=t)
    with pytest.raises(ValueError, match="uniformly sampled"):
        op.prepare_coordinates(t**2, q, method="butterworth_fd")
    with pytest.raises(ValueError, match="NaN"):
        op.prepare_coordinates(t, np.where(t > 0.1, np.nan, q))
    with pytest.raises(ValueError, match=r"`q` must have time on axis 0"):
        op.prepare_coordinates(t, q[:-1])


def test_opensim_id_times_match_produced_reference():
    tab = read_table(_need(IK_MOT))
    ref = read_table(_need(ID_STO))
    times = op.opensim_id_times(tab.time, 15.0, (0.0, 9.9666))
    assert times.shape == ref.time.shape
    np.testing.assert_allclose(times, ref.time, rtol=0, atol=1e-8)  # file precision: 8 decimals
    assert times[0] < 0.0 < times[1]  # resampled grid: the first row precedes the start time
    no_filter = op.opensim_id_times(tab.time, None, (0.1, 0.2))
    i0 = int(np.flatnonzero(tab.time == no_filter[0])[0])
    assert tab.time[i0] <= 0.1 < tab.time[i0 + 1]  # findIndex: the last row at or before
    assert no_filter[-1] <= 0.2 < tab.time[i0 + no_filter.size]
    np.testing.assert_array_equal(no_filter, tab.time[i0 : i0 + no_filter.size])


@pytest.mark.oracle
def test_opensim_pipeline_on_hamner_ik_at_15_hz():
    osim = _osim()
    path = _need(IK_MOT)
    tab = read_table(path)
    s = osim.Storage(str(path))
    s.pad(s.getSize() // 2)
    s.lowpassIIR(15.0)
    rows_ref, filt_ref = _storage_arrays(osim, s)
    spline, rows = op.opensim_coordinate_spline(tab.time, tab.data, 15.0)
    np.testing.assert_array_equal(rows, rows_ref)  # same resampling grid, bit for bit
    assert _rel(spline(rows), filt_ref) < 1e-13
    gcv = osim.GCVSplineSet(5, s)
    times = op.opensim_id_times(tab.time, 15.0, (0.0, 9.9666))[::9]
    q, qd, qdd = op.prepare_coordinates(tab.time, tab.data, 15.0, times=times)
    for name in ("pelvis_ty", "hip_flexion_r", "knee_angle_r", "ankle_angle_l", "arm_flex_r"):
        j = tab.labels.index(name)
        ref = _gcv_eval(osim, gcv, j, times)
        mine = np.column_stack([q[:, j], qd[:, j], qdd[:, j]])
        assert _rel(mine, ref) < 1e-9, name


@pytest.mark.oracle
def test_opensim_pipeline_without_filter_and_nonuniform_times(tmp_path):
    osim = _osim()
    rng = np.random.default_rng(9)
    t = np.cumsum(rng.uniform(0.008, 0.012, size=60))
    x = np.column_stack([np.sin(5 * t), np.cos(3 * t) * t])
    s = _storage(osim, tmp_path, t, x)
    gcv = osim.GCVSplineSet(5, s)
    q, qd, qdd = op.prepare_coordinates(t, x)
    for j in range(2):
        mine = np.column_stack([q[:, j], qd[:, j], qdd[:, j]])
        assert _rel(mine, _gcv_eval(osim, gcv, j, t)) < 1e-9
    s2 = _storage(osim, tmp_path, t, x, name="s2.sto")
    s2.pad(s2.getSize() // 2)
    s2.lowpassIIR(8.0)  # non-uniform: OpenSim resamples at the smallest step
    rows_ref, filt_ref = _storage_arrays(osim, s2)
    spline, rows = op.opensim_coordinate_spline(t, x, 8.0)
    np.testing.assert_array_equal(rows, rows_ref)
    assert _rel(spline(rows), filt_ref) < 1e-12
