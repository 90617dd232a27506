"""References beyond the sine (ehss_sym.reference): closed-form step responses, a file reference that
reproduces the sine run, the numeric and symbolic definitions against each other, TOML tables and
their errors, the stroke bound from the actual samples."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from ehss_sym import PRESETS, simulate
from ehss_sym.cli import main as simulate_main
from ehss_sym.errors import InputError
from ehss_sym.fastpath import KernelSpec, kernel
from ehss_sym.reference import (SINE, FileReference, MultisineReference, PointToPointReference, StepReference,
                                reference_expression, reference_values)
from ehss_sym.scenario import Scenario, load_scenario
from ehss_sym.simulation import loop_config
from tuning.limits import stroke_bound_closed_form, stroke_bound_samples


def reduced(**kw) -> Scenario:
    """Eq. 15 with b0 = 1 and no disturbance: y'' = i exactly."""
    return replace(PRESETS["reduced"], fb_amplitude=0.0, **kw)


KP, KD, A = 100.0, 10.0, 0.3


@pytest.mark.parametrize("opts, atol", [(dict(integrator="rk", substeps=16), 1e-12),
                                        (dict(integrator="cvodes", rtol=1e-12, atol=1e-14), 1e-9)])
def test_continuous_pd_step_on_reduced_plant_matches_closed_form(opts, atol):
    """y'' = b0*i, i = Kp*(A - y) - Kd*y' (continuous PD, y_d' = 0 after the step at t = 0):
    y'' + b0 Kd y' + b0 Kp y = b0 Kp A, y(0) = y'(0) = 0. With b0 = 1, Kp = 100, Kd = 10:
    w_n = sqrt(Kp) = 10 rad/s, zeta = Kd/(2 w_n) = 0.5, w_d = w_n sqrt(1 - zeta^2), and
    y(t) = A (1 - exp(-zeta w_n t) (cos w_d t + zeta/sqrt(1 - zeta^2) sin w_d t)).
    Tolerances: RK4 at 16 steps per ms errs O(h^4) ~ 1e-15 m (measured 1.5e-15); CVODES restarts every
    sample, and at (rtol, atol) = (1e-12, 1e-14) its global error was 7e-11 m (at 1e-10 it is 3e-8)."""
    sc = reduced(reference=StepReference(A, 0.0), horizon=1.0)
    r = simulate(sc, "pd", {"Kp": KP, "Kd": KD}, mode="continuous", **opts)
    wn, zeta = math.sqrt(KP), KD / (2 * math.sqrt(KP))
    wd = wn * math.sqrt(1 - zeta**2)
    t = r.t
    y = A * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)))
    assert r.status == "ok"
    np.testing.assert_allclose(r.y, y, rtol=0, atol=atol)
    np.testing.assert_array_equal(r.y_d, np.full_like(t, A))


def test_sampled_pd_step_on_reduced_plant_matches_discrete_closed_form():
    """Sampled PD (R10) on y'' = i with the current held over each sample: the exact ZOH map is
    y+ = y + Ts v + Ts^2/2 i, v+ = v + Ts i (RK4 is exact on it, i constant). With the state
    z_k = (y_k, v_k, e_{k-1}) the loop is z_{k+1} = M z_k + n r_k; for the step r_k = A from k0 on,
    z* = (A, 0, 0) is the fixed point, so z_k = z* + M^(k - k0) (z_{k0} - z*), z_{k0} = 0 (the loop
    rests at 0 before the step). Tolerance 1e-12 m: rounding only."""
    Ts, k0 = 1e-3, 100
    sc = reduced(reference=StepReference(A, 0.0995), horizon=0.5)  # the step acts from t_100 = 0.1 s
    r = simulate(sc, "pd", {"Kp": KP, "Kd": KD}, mode="sampled", integrator="rk")
    # i_k = Kp e_k + Kd (e_k - e_{k-1})/Ts with e_k = r - y_k
    ce, cp = KP + KD / Ts, -KD / Ts  # i = ce*e_k + cp*e_{k-1}
    M = np.array([[1 - Ts**2 / 2 * ce, Ts, Ts**2 / 2 * cp], [-Ts * ce, 1, Ts * cp], [-1, 0, 0]])
    zs = np.array([A, 0.0, 0.0])
    y = np.zeros(sc.n_samples + 1)
    for k in range(k0, sc.n_samples + 1):
        y[k] = (zs + np.linalg.matrix_power(M, k - k0) @ (np.zeros(3) - zs))[0]
    assert r.status == "ok"
    np.testing.assert_allclose(r.y, y, rtol=0, atol=1e-12)
    assert r.y_d[k0 - 1] == 0.0 and r.y_d[k0] == A


def _sine_file(tmp_path, sc: Scenario, name="sine.csv"):
    t = np.arange(sc.n_samples + 1) * sc.Ts
    yd = sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * t)
    path = tmp_path / name
    path.write_text("t,y_d\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, yd)))
    return path


@pytest.mark.parametrize("controller, mode, integrator", [("pd", "sampled", "rk"), ("adrc", "sampled", "rk"),
                                                          ("pd", "sampled", "cvodes")])
def test_file_reference_equal_to_the_sine_reproduces_the_sine_run(tmp_path, controller, mode, integrator):
    """A file holding the sine at every sample time t_k: the sampled controller reads the same y_d(t_k)
    (linear interpolation is exact at its rows), so the run is the sine run to rounding."""
    sine = PRESETS["paper"].with_horizon(0.15 if controller == "adrc" else 0.5)
    path = _sine_file(tmp_path, sine)
    filed = replace(sine, reference=FileReference.from_csv(path))
    a = simulate(sine, controller, mode=mode, integrator=integrator)
    b = simulate(filed, controller, mode=mode, integrator=integrator)
    assert a.status == b.status
    np.testing.assert_allclose(b.y_d, a.y_d, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.y, a.y, rtol=0, atol=1e-11)
    assert b.metrics.mae_m == pytest.approx(a.metrics.mae_m, rel=1e-9)


def test_file_reference_reproduces_the_sine_in_the_fast_path_kernels(tmp_path):
    """The fast path (reference samples and the controller's y_d inside the compiled kernel)."""
    sine = PRESETS["paper"].with_horizon(0.3)
    filed = replace(sine, reference=FileReference.from_csv(_sine_file(tmp_path, sine)))
    outs = []
    for sc in (sine, filed):
        cfg = loop_config(sc, "pd", "sampled", "rk", 4)
        outs.append(np.array(kernel(KernelSpec(sc, cfg, "objective", (0, 1)), True)(g=[2.0, 0.06])["dJ"]).ravel())
        outs.append(np.array(kernel(KernelSpec(sc, cfg, "metrics"), False)(g=[2.0, 0.06])["stats"]).ravel())
    np.testing.assert_allclose(outs[2], outs[0], rtol=1e-10)
    np.testing.assert_allclose(outs[3], outs[1], rtol=1e-10)


REFS = [StepReference(0.3, 0.1), PointToPointReference(0.4, 0.2, 0.05, start=-0.1),
        PointToPointReference(-0.3, 0.1, 0.0, profile="cycloidal"),
        MultisineReference((0.1, 0.05), (1.0, 3.0), (0.0, 0.7)),
        FileReference((0.0, 0.1, 0.3, 1.0), (0.0, 0.1, 0.25, 0.2))]


@pytest.mark.parametrize("ref", REFS, ids=lambda r: r.kind)
def test_numeric_and_symbolic_definitions_agree(ref):
    """reference_values (numpy) = reference_expression (CasADi SX) at times including the kinks."""
    t = np.concatenate([np.linspace(-0.05, 1.2, 301), [0.0, 0.1, 0.25, 0.3, 1.0]])
    sc = replace(PRESETS["paper"], reference=ref)
    ts = ca.SX.sym("t")
    f = ca.Function("f", [ts], list(reference_expression(ref, ts)))
    yd_s = np.array([float(f(x)[0]) for x in t])
    yd_dot_s = np.array([float(f(x)[1]) for x in t])
    yd, yd_dot = reference_values(sc, t)
    np.testing.assert_allclose(yd_s, yd, rtol=0, atol=1e-15)
    np.testing.assert_allclose(yd_dot_s, yd_dot, rtol=0, atol=1e-12)


@pytest.mark.parametrize("ref", REFS[1:], ids=lambda r: r.kind)
def test_derivative_is_the_derivative_of_the_reference(ref):
    """y_d' against central differences of y_d (h = 1e-6 s: error O(h^2 y_d''') ~ 1e-9), away from
    the kinks of the file's linear interpolation."""
    sc = replace(PRESETS["paper"], reference=ref)
    t = np.linspace(0.0123, 0.9871, 97)
    if ref.kind == "file":
        t = t[np.min(np.abs(t[:, None] - np.array(ref.times)[None, :]), axis=1) > 1e-3]
    h = 1e-6
    fd = (reference_values(sc, t + h)[0] - reference_values(sc, t - h)[0]) / (2 * h)
    np.testing.assert_allclose(reference_values(sc, t)[1], fd, rtol=0, atol=1e-6)


@pytest.mark.parametrize("profile", ["quintic", "cycloidal"])
def test_point_to_point_boundaries(profile):
    """Starts at `start` with zero velocity at `time`, ends at start + distance at rest."""
    ref = PointToPointReference(0.4, 0.2, 0.05, start=-0.1, profile=profile)
    sc = replace(PRESETS["paper"], reference=ref)
    yd, v = reference_values(sc, np.array([0.0, 0.05, 0.15, 0.25, 0.5]))
    np.testing.assert_allclose(yd, [-0.1, -0.1, 0.1, 0.3, 0.3], atol=1e-15)
    np.testing.assert_allclose(v[[0, 1, 3, 4]], 0.0, atol=1e-15)
    peak = {"quintic": 1.875, "cycloidal": 2.0}  # s'(1/2) = 30/16 (quintic), 2 (cycloidal)
    assert v[2] == pytest.approx(peak[profile] * 0.4 / 0.2, rel=1e-12)


def _toml(tmp_path, text: str, name="sc.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_toml_tables_for_every_kind(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "move.csv").write_text("# recorded move\nt,y_d\n0,0\n0.2,0.1\n\n0.5,0.1\n")
    assert load_scenario(_toml(tmp_path, 'reference = { kind = "step", amplitude = 0.3, time = 0.1 }')).reference \
        == StepReference(0.3, 0.1)
    ramp = load_scenario(_toml(tmp_path, 'reference = { kind = "ramp", distance = 0.2, duration = 0.5 }'))
    assert ramp.reference == PointToPointReference(0.2, 0.5) and ramp.reference.kind == "point-to-point"
    ms = load_scenario(_toml(tmp_path, 'reference = { kind = "multisine", amplitudes = [0.1, 0.2], '
                                       'frequencies = [0.5, 1.5] }'))
    assert ms.reference == MultisineReference((0.1, 0.2), (0.5, 1.5), (0.0, 0.0))
    assert ms.period_samples == 2000
    f = load_scenario(_toml(tmp_path, '[reference]\nkind = "file"\npath = "data/move.csv"\n'))
    assert f.reference.times == (0.0, 0.2, 0.5) and f.reference.values == (0.0, 0.1, 0.1)
    assert f.period_samples is None
    sine = load_scenario(_toml(tmp_path, 'reference = { kind = "sine", amplitude = 0.5, frequency = 2.0 }'))
    assert (sine.reference, sine.yd_amplitude, sine.yd_frequency, sine.period_samples) == (SINE, 0.5, 2.0, 500)
    flat = load_scenario(_toml(tmp_path, 'yd_amplitude = 0.5\nyd_frequency = 2.0\n'))
    assert flat == replace(sine, name=flat.name)
    assert json.loads(json.dumps(f.as_dict()))["reference"]["kind"] == "file"
    assert sine.as_dict()["reference"] == {"kind": "sine", "amplitude": 0.5, "frequency": 2.0}


@pytest.mark.parametrize("text, words", [
    ('reference = { kind = "steps", amplitude = 0.3 }', ["'reference.kind'", "allowed: sine, step"]),
    ('reference = { kind = "step" }', ["'reference.amplitude'", "required"]),
    ('reference = { kind = "step", amplitude = 0.3, tim = 0.1 }', ["'reference.tim'", "allowed: kind, amplitude"]),
    ('reference = { kind = "step", amplitude = "big" }', ["'reference.amplitude'", "number"]),
    ('reference = { kind = "step", amplitude = 0.3, time = -1.0 }', ["'reference.time'", ">= 0"]),
    ('reference = { kind = "ramp", distance = 0.3, duration = 0.0 }', ["'reference.duration'", "> 0"]),
    ('reference = { kind = "ramp", distance = 0.3, duration = 1, profile = "s" }', ["'reference.profile'", "quintic"]),
    ('reference = { kind = "multisine", amplitudes = [0.1], frequencies = [1, 2] }', ["same length"]),
    ('reference = { kind = "multisine", amplitudes = [0.1], frequencies = [-1] }', ["'reference.frequencies'"]),
    ('reference = { kind = "file", path = "missing.csv" }', ["missing.csv", "not found"]),
    ('reference = { kind = "file", path = "bad.csv" }', ["bad.csv", "line 3"]),
    ('reference = { kind = "file", path = "back.csv" }', ["back.csv", "strictly increasing"]),
    ('reference = { kind = "file", path = "one.csv" }', ["one.csv", "two rows"]),
    ('reference = 3', ["'reference' must be a table"]),
    ('yd_amplitude = 0.2\nreference = { kind = "step", amplitude = 0.3 }', ["'yd_amplitude'", "sine reference only"]),
    ('yd_amplitude = 0.2\nreference = { kind = "sine", amplitude = 0.3 }', ["'yd_amplitude'", "'reference.amplitude'"]),
])
def test_bad_reference_tables_name_the_key(tmp_path, text, words):
    (tmp_path / "bad.csv").write_text("t,y\n0,0\n0.1,zero\n")
    (tmp_path / "back.csv").write_text("0,0\n0.2,0\n0.1,0\n")
    (tmp_path / "one.csv").write_text("0,0\n")
    with pytest.raises(InputError) as exc:
        load_scenario(_toml(tmp_path, text))
    msg = str(exc.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_bad_reference_file_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    (tmp_path / "bad.csv").write_text("t,y\n0,0\n0.1,zero\n")
    toml = _toml(tmp_path, 'reference = { kind = "file", path = "bad.csv" }')
    out = tmp_path / "out.json"
    assert simulate_main(["--controller", "pd", "--scenario", str(toml), "--json", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "bad.csv" in err and "line 3" in err
    assert not out.exists()


def test_simulate_command_accepts_a_step_reference(tmp_path, capsys):
    toml = _toml(tmp_path, 'preset = "reduced"\nfb_amplitude = 0.0\nhorizon = 0.2\n'
                           'reference = { kind = "step", amplitude = 0.3 }')
    out = tmp_path / "out.json"
    assert simulate_main(["--controller", "pd", "--scenario", str(toml), "--json", str(out),
                          "--integrator", "rk"]) == 0
    rec = json.loads(out.read_text())
    assert rec["scenario"]["reference"] == {"kind": "step", "amplitude": 0.3, "time": 0.0}
    assert rec["steady_mae_mm"] is None and rec["lag_ms"] is None  # no period: no steady-state metrics


def test_stroke_bound_uses_the_actual_reference():
    """A step of 0.7 m at 0.1005 s on the paper plant (stroke s = V0/A1): the samples k = 101..500 of
    k = 1..500 exceed s by 0.7 - s, so the bound is 400/500*(0.7 - s)."""
    sc = replace(PRESETS["paper"].with_horizon(0.5), reference=StepReference(0.7, 0.1005))
    s = sc.params.stroke
    assert stroke_bound_samples(sc) == pytest.approx(400 / 500 * (0.7 - s), rel=1e-12)
    assert stroke_bound_closed_form(sc) == stroke_bound_samples(sc)
    paper = PRESETS["paper"]
    assert stroke_bound_closed_form(paper) == pytest.approx(stroke_bound_samples(paper), rel=1e-3)


def test_sine_scenario_is_unchanged():
    """The default reference is the sine, carried by p exactly as before (no spec in the loop config)."""
    sc = PRESETS["paper"]
    assert sc.reference is SINE and loop_config(sc, "pd").reference is None
    t = np.arange(5) * 0.1
    np.testing.assert_array_equal(reference_values(sc, t)[0], sc.yd_amplitude * np.sin(2 * np.pi * t))


def test_to_csv_and_to_frame_hold_named_columns_with_units(tmp_path):
    """CSV rows are the result's arrays exactly (repr round-trips); the last row has no current."""
    r = simulate(PRESETS["paper"].with_horizon(0.01), "adrc", integrator="rk")
    path = tmp_path / "run.csv"
    r.to_csv(path)
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:8] == ["t_s", "y_d_m", "y_m", "error_m", "v_m_per_s", "P1_Pa", "P2_Pa", "current"]
    assert "z3_m_per_s2" in header and len(lines) == len(r.t) + 1
    rows = [ln.split(",") for ln in lines[1:]]
    np.testing.assert_array_equal([float(x[header.index("y_m")]) for x in rows], r.y)
    np.testing.assert_array_equal([float(x[7]) for x in rows[:-1]], r.current)
    assert rows[-1][7] == "" and "nan" not in path.read_text().lower()
    pd = pytest.importorskip("pandas")
    frame = r.to_frame()
    assert list(frame.columns) == header and frame.attrs["units"]["P1_Pa"] == "Pa"
    np.testing.assert_array_equal(frame["P2_Pa"].to_numpy(), r.P2)
    assert frame["current"].isna().tolist() == [False] * len(r.current) + [True]
    assert pd.read_csv(path)["t_s"].tolist() == r.t.tolist()


hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies
_num = st.floats(-1.0, 1.0, allow_nan=False)
_pos = st.floats(0.01, 2.0, allow_nan=False)
_refs = st.one_of(
    st.builds(StepReference, _num, st.floats(0.0, 1.0)),
    st.builds(PointToPointReference, _num, _pos, st.floats(0.0, 1.0), _num, st.sampled_from(["quintic", "cycloidal"])),
    st.integers(1, 4).flatmap(lambda n: st.builds(
        MultisineReference, st.lists(_num, min_size=n, max_size=n), st.lists(_pos, min_size=n, max_size=n),
        st.lists(_num, min_size=n, max_size=n))),
    st.lists(st.tuples(st.floats(0.001, 0.5), _num), min_size=2, max_size=20).map(
        lambda rows: FileReference(tuple(np.cumsum([r[0] for r in rows]) - rows[0][0]), tuple(r[1] for r in rows))),
)


@hypothesis.settings(max_examples=40, deadline=None)
@hypothesis.given(ref=_refs, t=st.lists(st.floats(-0.5, 3.0, allow_nan=False), min_size=1, max_size=8))
def test_numeric_and_symbolic_references_agree_for_any_spec(ref, t):
    """For any spec of any kind and any times: the numpy and the CasADi definitions give the same y_d
    and y_d' (to rounding; 1e-9 relative to the spec's scale of amplitudes and frequencies)."""
    sc = replace(PRESETS["paper"], reference=ref)
    ts = ca.SX.sym("t")
    f = ca.Function("f", [ts], list(reference_expression(ref, ts)))
    yd, yd_dot = reference_values(sc, np.array(t))
    sym = np.array([[float(v) for v in f(x)] for x in t])
    np.testing.assert_allclose(sym[:, 0], yd, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sym[:, 1], yd_dot, rtol=1e-9, atol=1e-9)
