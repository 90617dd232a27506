"""The benchmark's accuracy cases: which files become cases, and the open-loop row against CVODES."""
from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.__main__ import OPEN_LOOP, load_cases, open_loop_row
from ehss_sym.simulation import resolve_scenario


def test_verified_limit_currents_of_the_right_length_become_open_loop_cases(tmp_path):
    lim = tmp_path / "limit.json"
    lim.write_text(json.dumps({"scenario": "paper", "profiles": {
        "paper": {"status": "verified", "current": [0.5] * 10},
        "practical": {"status": "not_verified", "current": [0.5] * 10},
        "short": {"status": "verified", "current": [0.5] * 9}}}))
    cases = load_cases(tmp_path / "missing.json", lim, 10)
    assert [c[0] for c in cases] == ["bench_pd", "bench_adrc", "limit_paper"]
    assert cases[-1][1] == OPEN_LOOP and cases[-1][2] == [0.5] * 10
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"scenario": "long-stroke", "profiles": {"paper": {"status": "verified",
                                                                                    "current": [0.5] * 10}}}))
    assert [c[0] for c in load_cases(tmp_path / "missing.json", other, 10)] == ["bench_pd", "bench_adrc"]


def test_open_loop_row_converges_to_cvodes_with_the_steps():
    """A held current moving the piston +-0.15 m: RK4's MAE difference to CVODES (rtol 1e-12) falls from
    about 7e-10 at one step per sample to the reference's own level (about 4e-12) at 8; step doubling at
    1e-8 is below 1e-10; CVODES at rtol 1e-10 is within 1e-9 of the reference."""
    sc = resolve_scenario("paper", 0.2)
    t = np.arange(sc.n_samples) * sc.Ts
    cur = 6.0 * np.sin(2 * np.pi * 3.0 * t) + 2.0 * np.sign(np.sin(2 * np.pi * 7.0 * t))
    row = open_loop_row(sc, cur)
    d = row["rel_diff"]
    assert row["status"] == "ok" and row["valid_samples"] == sc.n_samples
    assert d["rk1"] > 1e-10 and d["rk8"] < 1e-11
    assert d["adaptive_1e-08"] < 1e-10
    assert row["cvodes_1e-10_rel_diff"] < 1e-9


@pytest.mark.parametrize("case", ["met", "not met"])
def test_accurate_setting_is_the_cheapest_meeting_the_target_else_the_most_accurate_and_names_the_case(
        case, monkeypatch):
    """A hand-made accuracy table: when some settings meet ``ACCURACY`` on every case, the cheaper of the first
    uniform and the loosest step-doubling one is chosen; when none does on one case, the most accurate
    step-doubling setting is timed and that case is named."""
    import benchmarks.__main__ as B

    names = [B.setting_name(n, None) for n in B.UNIFORM] + [B.setting_name(1, t) for t in B.ADAPTIVE]
    good = {s: 1e-9 for s in names}
    good["rk1"] = good["rk2"] = 1e-3  # uniform meets it from 4 steps on
    hard = {s: 3e-6 for s in names}
    hard[B.setting_name(1, B.ADAPTIVE[-2])] = 2e-6  # the most accurate one: not the tightest tolerance
    if case == "met":
        hard = dict(good, **{B.setting_name(1, B.ADAPTIVE[0]): 5e-6})  # step doubling from the 2nd tolerance on
    table = {"a": {"rel_diff": good}, "b": {"rel_diff": hard}}
    cost, called = {(4, None): 2.0, (1, B.ADAPTIVE[1]): 1.0}, []

    def kernel(spec):  # a stand-in kernel that says which setting it is when it runs
        return lambda **kw: called.append((spec.cfg.substeps, spec.substep_tol))

    def cpu_times(fns, repeat, warmup=1):
        fns[0]()
        return [cost.get(called[-1], 1.0)]

    monkeypatch.setattr(B, "kernel", kernel)
    monkeypatch.setattr(B, "paired_cpu_times", cpu_times)
    monkeypatch.setattr(B, "GAINS", {"pd": [1.0, 1.0]})
    out = {}
    sc = resolve_scenario("paper", 0.01)
    got = B.accurate_setting(sc, table, 1, out, lambda msg: None)
    if case == "met":
        assert got == (1, B.ADAPTIVE[1]) and "accuracy_failing_cases" not in out
        assert out["uniform_substeps_needed"] == 4
    else:
        assert got == (1, B.ADAPTIVE[-2]) and out["accuracy_failing_cases"] == ["b"]
        assert out["mae_rel_diff_accurate_max"] == 2e-6


def _study_stepper(method):
    """The study's step on a 4-state test ODE with known solutions (i held, here a rate):
    x0' = -x0^2 (1/(1+t)), x1' = cos t (sin t), x2' = i x2 (e^{i t}), x3' = L (x3 - cos t) - sin t (cos t), L = -5."""
    import casadi as ca

    from benchmarks import integrators as I

    lam = -5.0

    def f(x, i, t):
        return ca.vertcat(-x[0] ** 2, ca.cos(t), i * x[2], lam * (x[3] - ca.cos(t)) - ca.sin(t))

    x, i, t, h = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("h")
    jac = ca.Function("J", [x, i, t], [ca.jacobian(f(x, i, t), x), ca.jacobian(f(x, i, t), t)])
    if method == "embedded3":
        out = I.embedded_step(f, x, i, t, h)[1]
    else:
        out = I.method_step(method, f, jac, x, i, t, h)
    return ca.Function("step", [x, i, t, h], [out])


def _global_error(method, n, T=1.0, rate=-0.7):
    step = _study_stepper(method)
    x, h = np.array([1.0, 0.0, 1.0, 1.0]), T / n
    for k in range(n):
        x = np.array(step(x, rate, k * h, h), float).ravel()
    exact = np.array([1 / (1 + T), np.sin(T), np.exp(rate * T), np.cos(T)])
    return np.max(np.abs(x - exact))


@pytest.mark.parametrize("method, order", [("rk4", 4), ("dp5", 5), ("ros2", 2), ("embedded3", 3)])
def test_study_integrators_converge_at_their_order(method, order):
    """Global error on exact solutions falls as h^order: log2 of the ratio between 20 and 40 steps."""
    e1, e2 = _global_error(method, 20), _global_error(method, 40)
    assert abs(np.log2(e1 / e2) - order) < 0.3, (e1, e2)


def test_ros2_stays_on_a_stiff_solution_where_rk4_explodes():
    """x' = L (x - cos t) - sin t with L = -1e6 and h = 0.01 (h L = -1e4): L-stable ROS2 stays within
    1e-3 of cos t over 100 steps; RK4 (stable only for |h L| < 2.8) blows up."""
    import casadi as ca

    from benchmarks import integrators as I

    def f(x, i, t):
        return ca.vertcat(0 * x[0], 0 * x[1], 0 * x[2], -1e6 * (x[3] - ca.cos(t)) - ca.sin(t))

    x, i, t, h = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("h")
    jac = ca.Function("J", [x, i, t], [ca.jacobian(f(x, i, t), x), ca.jacobian(f(x, i, t), t)])
    ros2 = ca.Function("ros2", [x, i, t, h], [I.ros2_step(f, jac, x, i, t, h)])
    rk4 = ca.Function("rk4", [x, i, t, h], [I.explicit_step(f, x, i, t, h, I.RK4)])
    a = b = np.array([0.0, 0.0, 0.0, 1.0])
    for k in range(100):
        a = np.array(ros2(a, 0, k * 0.01, 0.01), float).ravel()
        b = np.array(rk4(b, 0, k * 0.01, 0.01), float).ravel()
    assert abs(a[3] - np.cos(1.0)) < 1e-3
    assert not abs(b[3]) < 1e10


@pytest.mark.parametrize("ctrl", ["pd", "adrc"])
def test_study_rk4_loop_is_the_simulate_loop(ctrl):
    """The study's own sampled loop with RK4 gives simulate's RK4 MAE (the same discretisation written
    apart), so its DP5 and ROS2 columns differ from the RK4 ones by the integrator only."""
    from benchmarks import integrators as I
    from benchmarks.__main__ import GAINS, cfg_of
    from ehss_sym import simulate
    from ehss_sym.fastpath import KernelSpec, reference_samples

    sc = resolve_scenario("paper", 0.3)
    g = GAINS[ctrl]
    yd = reference_samples(KernelSpec(sc, cfg_of(sc, ctrl, 1), "metrics"))
    for n in (2, 4):
        mae, n_valid = I.run_mae(sc, I.closed_loop_run(sc, ctrl, g, "rk4", n), yd)
        ref = simulate(sc, ctrl, g, integrator="rk", substeps=n)
        assert n_valid == len(ref.t) - 1 == sc.n_samples
        assert abs(mae / ref.metrics.mae_mm - 1) < 1e-12


def test_study_out_file_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    import benchmarks.integrators as bi

    monkeypatch.setattr(bi, "measure", lambda log: pytest.fail("measured despite a bad --out"))
    f = tmp_path / "file"
    f.write_text("x")
    assert bi.main(["--out", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "not an existing directory" in err[0]
