"""The fast path (``ehss_sym.fastpath``): compiled kernel vs the VM, vs finite differences, cache, fallback.

Truths: (i) the same kernel in CasADi's virtual machine (the compiled C must give its numbers to
rounding: 1e-10 relative, floor 1e-12); (ii) the plain ``closed_loop`` Function (no fast path) for
the values, and central finite differences of it for the gradients (h = 1e-5 in log-gain: the RK4
loop is smooth at these points, FD truncation ~h^2 and rounding ~1e-16/h, see test_gradients.py, so
tolerance 1e-5 with floor 1e-6); (iii) the two sensitivity methods against each other (1e-9).
Horizons are short (0.05-0.2 s) and the compiled kernels few, so the cold-cache CI run stays fast.
"""
from __future__ import annotations


import numpy as np
import pytest

from ehss_sym import adaptive, fastpath
from ehss_sym.closedloop import closed_loop, sample_times
from ehss_sym.fastpath import CONSTRAINT_NAMES, STATS, KernelSpec, kernel, vm_kernel
from ehss_sym import simulate
from ehss_sym.plant import parameter_vector
from ehss_sym.scenario import preset, with_overrides
from ehss_sym.simulation import initial_loop_state, loop_config, resolve_scenario
from tuning.bandwidth import adrc_from_bandwidths
from ehss_sym.gains import gains_vector, make_gains

HAVE_CC = fastpath.find_compiler() is not None


def spec(controller: str, horizon: float, kind: str = "objective", sens=(), method: str = "auto",
         scenario="paper", param_input: bool = False) -> KernelSpec:
    sc = resolve_scenario(scenario, horizon)
    return KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", 4, 1e-8, 1e-10), kind, tuple(sens), method,
                      param_input)


def plain_Jc(sp: KernelSpec, g) -> tuple[float, np.ndarray]:
    """J [mm] and the six constraints from the plain closed_loop trajectory (no kernel involved)."""
    sc, cfg = sp.scenario, sp.cfg
    X, _ = closed_loop(cfg)(initial_loop_state(sc, cfg), g, parameter_vector(sc))
    X = np.array(X)
    t = sample_times(cfg)[1:]
    e = sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * t) - X[0]
    J = 1e3 * np.sum(np.sqrt(e**2 + fastpath.EPS_M**2)) / cfg.n_samples
    par = sc.params
    s, span = par.stroke, par.Ps - par.Pr
    c = np.array([(X[0].max() - s) / s, (-X[0].min() - s) / s, (X[2].max() - par.Ps) / span,
                  (par.Pr - X[2].min()) / span, (X[3].max() - par.Ps) / span, (par.Pr - X[3].min()) / span])
    return float(J), c


def outputs(f, g, p=None) -> list[np.ndarray]:
    """The kernel's outputs in order; with p, called as ``f(g=..., p=...)``."""
    out = f(g=g) if p is None else f(g=g, p=p)
    return [np.array(out[n], float) for n in f.name_out()]


def rel(a, b, floor):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.maximum(np.abs(b), floor)))


PD_G = [20.0, 2.0]
ADRC_G = gains_vector(adrc_from_bandwidths(300.0, 5.0))


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
def test_compiled_kernel_matches_vm_values_and_gradients():
    """PD over 0.2 s, both gains differentiated: compiled C == VM to 1e-10 relative (floor 1e-12)."""
    sp = spec("pd", 0.2, sens=(0, 1))
    comp, vm = kernel(sp), vm_kernel(sp)
    assert comp.class_name() == "External", "a compiler exists: the kernel must be compiled"
    assert comp.name_out() == vm.name_out() == ["J", "c", "ks", "qmax", "dJ", "dc", "dks"]
    for name, a, b in zip(comp.name_out(), outputs(comp, PD_G), outputs(vm, PD_G)):
        assert rel(a, b, 1e-12) <= 1e-10, name


@pytest.mark.parametrize("controller, horizon, g", [("pd", 0.2, PD_G), ("adrc", 0.05, ADRC_G)])
def test_kernel_values_equal_plain_closed_loop_and_gradients_match_central_fd(controller, horizon, g):
    """VM kernel: J, c equal the plain closed_loop trajectory's (1e-12); dJ, dc (every gain but ADRC's b0,
    chain rule to log-gains) match central FD of the plain trajectory (h = 1e-5, tol 1e-5, floor 1e-6)."""
    sens = (0, 1) if controller == "pd" else tuple(range(1, 8))
    sp = spec(controller, horizon, sens=sens)
    out = dict(zip(vm_kernel(sp).name_out(), outputs(vm_kernel(sp), g)))
    J, c, dJ, dc = out["J"], out["c"], out["dJ"], out["dc"]
    J0, c0 = plain_Jc(sp, g)
    assert J.item() == pytest.approx(J0, rel=1e-12)
    np.testing.assert_allclose(c.ravel(), c0, rtol=0, atol=1e-12)
    h = 1e-5
    fJ, fc = np.zeros(len(sens)), np.zeros((len(CONSTRAINT_NAMES), len(sens)))
    for j, k in enumerate(sens):
        gp, gm = list(g), list(g)
        gp[k] *= np.exp(h)
        gm[k] *= np.exp(-h)
        (Jp, cp), (Jm, cm) = plain_Jc(sp, gp), plain_Jc(sp, gm)
        fJ[j], fc[:, j] = (Jp - Jm) / (2 * h), (cp - cm) / (2 * h)
    gs = np.array([g[k] for k in sens])
    assert rel(dJ.ravel() * gs, fJ, 1e-6) <= 1e-5
    assert rel(dc * gs, fc, 1e-6) <= 1e-5


def test_both_sensitivity_methods_agree():
    """ADRC, 7 gains, 0.05 s: forward directions through the sample vs the plant-Jacobian chain rule (1e-9)."""
    a = outputs(vm_kernel(spec("adrc", 0.05, sens=tuple(range(1, 8)), method="forward")), ADRC_G)
    b = outputs(vm_kernel(spec("adrc", 0.05, sens=tuple(range(1, 8)), method="plant_jacobian")), ADRC_G)
    for x, y in zip(a, b):
        assert rel(x, y, 1e-12) <= 1e-9


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """An empty cache directory, a cold in-process cache, and a working directory to keep clean."""
    cache, work = tmp_path / "cache", tmp_path / "work"
    work.mkdir()
    monkeypatch.setenv(fastpath.CACHE_ENV, str(cache))
    monkeypatch.chdir(work)
    fastpath.clear_kernel_cache()
    yield cache, work
    fastpath.clear_kernel_cache()


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
def test_second_build_hits_the_disk_cache_and_writes_nothing_else(fresh):
    """First build compiles once into $EHSS_CACHE_DIR; a second (in-process cache cleared) loads the same
    .so without compiling. Only the .so, its digest file and its (empty) lock file are left in the cache,
    nothing in the cwd."""
    cache, work = fresh
    sp = spec("pd", 0.01, kind="metrics")
    c0, h0 = STATS.compiles, STATS.cache_hits
    a = outputs(kernel(sp), PD_G)
    assert (STATS.compiles, STATS.cache_hits) == (c0 + 1, h0)
    fastpath.clear_kernel_cache()
    b = outputs(kernel(sp), PD_G)
    assert (STATS.compiles, STATS.cache_hits) == (c0 + 1, h0 + 1)
    np.testing.assert_array_equal(a[0], b[0])
    files = sorted(p.name for p in cache.iterdir() if not p.name.startswith("."))
    assert len(files) == 2 and files[0].endswith(".so") and files[0].startswith(sp.label), files
    assert files[1] == files[0] + ".sha256"  # the digest file checked before every load
    hidden = [p for p in cache.iterdir() if p.name.startswith(".")]
    assert [p.name for p in hidden] == [f".{files[0]}.lock"] and hidden[0].stat().st_size == 0
    assert list(work.iterdir()) == []


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
def test_a_build_waits_for_its_own_kernel_only(fresh):
    """While another process holds the build lock of kernel a, kernel b builds, and a waits until the lock
    is released (then finds nothing built and builds it itself)."""
    import subprocess
    import sys
    import threading

    cache, _ = fresh
    cache.mkdir()
    cc = fastpath.find_compiler()
    src = {n: f"int {n}_one(void) {{ return 1; }}\n" for n in ("ka", "kb")}
    target_a = cache / f"ka-{fastpath.source_key(src['ka'], cc)[:24]}.so"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open({str(target_a.with_name('.' + target_a.name + '.lock'))!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\nprint('held', flush=True)\nsys.stdin.read()\n")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        done = {}
        ta = threading.Thread(target=lambda: done.setdefault("a", fastpath.build_shared("ka", src["ka"], cc)))
        ta.start()
        b = fastpath.build_shared("kb", src["kb"], cc)  # not blocked by a's lock
        assert b.is_file()
        ta.join(timeout=2.0)
        assert ta.is_alive() and "a" not in done  # a waits for its lock
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    ta.join(timeout=60)
    assert done["a"] == target_a and target_a.is_file()


def test_no_compiler_falls_back_to_the_vm_and_says_so_once(fresh, monkeypatch, capsys):
    """With no compiler found the kernel is the VM's (same numbers), one stderr line for the process."""
    monkeypatch.setattr(fastpath, "find_compiler", lambda: None)
    monkeypatch.setattr(fastpath, "_SAID", set())
    c0, f0 = STATS.compiles, STATS.fallbacks
    f = kernel(spec("pd", 0.01, kind="metrics"))
    g = kernel(spec("adrc", 0.01, kind="metrics"))
    assert STATS.compiles == c0 and STATS.fallbacks == f0 + 2
    assert f.class_name() != "External" and g.class_name() != "External"
    np.testing.assert_allclose(outputs(f, PD_G)[0], outputs(vm_kernel(spec("pd", 0.01, kind="metrics")), PD_G)[0],
                               rtol=0, atol=0)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no C compiler" in err[0], err
    assert not fresh[0].exists() or list(fresh[0].iterdir()) == []


def test_kernel_spec_rejects_cvodes_and_bad_kinds():
    sc = resolve_scenario("paper", 0.01)
    with pytest.raises(Exception, match="rk"):
        KernelSpec(sc, loop_config(sc, "pd", "sampled", "cvodes", 4, 1e-8, 1e-10))
    with pytest.raises(Exception, match="kind"):
        KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 4, 1e-8, 1e-10), "nope")


# ----------------------------------------------------------------- parameter input, KS aggregates
PERTURBED = {"m": 7.7, "beta": 1.8e7, "kq": 3.157e-4, "Ps": 2.2e6, "V0": 1.035e-4, "fb_amplitude": 0.1}


def member(horizon: float):
    return with_overrides(preset("paper"), PERTURBED)


@pytest.mark.parametrize("compiled", [True, False])
def test_param_input_kernel_equals_the_folded_kernel_of_each_plant(compiled):
    """PD over 0.2 s, both gains: one param_input kernel, called with p of the paper plant and of a
    perturbed one (m, beta, kq, Ps, V0, disturbance), gives the numbers of the kernel with that plant's
    numbers folded in (1e-12 relative, floor 1e-12), and J, c equal the plain closed_loop run of that
    plant (1e-12). Compiled: the same kernel object serves both plants (one compile)."""
    if compiled and not HAVE_CC:
        pytest.skip("no C compiler")
    for sc in (preset("paper"), member(0.2)):
        sp = spec("pd", 0.2, sens=(0, 1), scenario=sc, param_input=True)
        f = kernel(sp, compiled)
        assert f is kernel(spec("pd", 0.2, sens=(0, 1), param_input=True), compiled)
        assert f.name_in() == ["g", "p"] and (f.class_name() == "External") == compiled
        got = outputs(f, PD_G, parameter_vector(sc.with_horizon(0.2)))
        folded = outputs(kernel(spec("pd", 0.2, sens=(0, 1), scenario=sc), compiled), PD_G)
        assert len(got) == len(folded) == 7
        for name, a, b in zip(f.name_out(), got, folded):
            assert rel(a, b, 1e-12) <= 1e-12, name
        J0, c0 = plain_Jc(spec("pd", 0.2, scenario=sc), PD_G)
        assert got[0].item() == pytest.approx(J0, rel=1e-12)
        np.testing.assert_allclose(got[1].ravel(), c0, rtol=0, atol=1e-12)


def _ks_from_simulation(sc, controller, g, horizon, rho):
    """KS and hard maxima of the 8 quantities from ``simulate`` (rk, 4 substeps): numpy log-sum-exp."""
    r = simulate(sc, controller, list(g), integrator="rk", substeps=4, horizon=horizon)
    assert r.status != "invalid" and len(r.current) == len(r.t) - 1
    par = sc.params
    s, span = par.stroke, par.Ps - par.Pr
    y, P1, P2, i = r.y[1:], r.P1[1:], r.P2[1:], r.current
    q = [y / s, -y / s, (P1 - par.Pr) / span, -(P1 - par.Pr) / span, (P2 - par.Pr) / span,
         -(P2 - par.Pr) / span, i, -i]
    ks = np.array([np.logaddexp.reduce(rho * qj) / rho for qj in q])
    return ks, np.array([qj.max() for qj in q])


@pytest.mark.parametrize("controller, horizon, g", [("pd", 0.2, PD_G), ("adrc", 0.05, ADRC_G)])
def test_ks_and_qmax_equal_numpy_log_sum_exp_of_a_simulated_trajectory(controller, horizon, g):
    """VM param_input objective kernel on the perturbed plant vs numpy's logaddexp over the trajectory of
    ``simulate`` (the plain closed_loop, rk 4 substeps): ks and qmax to 1e-12 relative (floor 1); also
    max q <= ks <= max q + log(N)/rho (rho = 200 and rho = 5)."""
    sc = member(horizon).with_horizon(horizon)
    for rho in (200.0, 5.0):
        sp = KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", 4), "objective", (), "auto", True, rho)
        out = dict(zip(vm_kernel(sp).name_out(), outputs(vm_kernel(sp), g, parameter_vector(sc))))
        ks0, qmax0 = _ks_from_simulation(sc, controller, g, horizon, rho)
        assert rel(out["ks"].ravel(), ks0, 1.0) <= 1e-12  # floor 1: ks(-i) is ~1e-14 (a cancellation)
        assert rel(out["qmax"].ravel(), qmax0, 1.0) <= 1e-12
        n = sc.n_samples
        assert np.all(out["ks"].ravel() >= qmax0 - 1e-12)
        assert np.all(out["ks"].ravel() <= qmax0 + np.log(n) / rho + 1e-12)


@pytest.mark.parametrize("controller, horizon, g, method", [("pd", 0.1, PD_G, "forward"),
                                                            ("adrc", 0.05, ADRC_G, "plant_jacobian"),
                                                            ("adrc", 0.05, ADRC_G, "forward")])
def test_dks_matches_central_finite_differences_of_ks(controller, horizon, g, method):
    """dks (param_input, perturbed plant, VM) against central FD of the kernel's own ks in log-gain
    (h = 1e-5; the KS is smooth, FD error ~h^2; tol 1e-5 relative to the largest entry of each
    quantity's row, since FD rounding is ~1e-16 |ks| / h there). rho = 50 so the
    aggregate is not dominated by one sample (the FD sees the sum)."""
    sc = member(horizon).with_horizon(horizon)
    sens = (0, 1) if controller == "pd" else tuple(range(1, 8))
    sp = KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", 4), "objective", sens, method, True, 50.0)
    f = vm_kernel(sp)
    p = parameter_vector(sc)
    out = f(g=g, p=p)
    dks = np.array(out["dks"]) * np.array([g[k] for k in sens])
    h = 1e-5
    fd = np.zeros_like(dks)
    for j, k in enumerate(sens):
        gp, gm = list(g), list(g)
        gp[k] *= np.exp(h)
        gm[k] *= np.exp(-h)
        fd[:, j] = (np.array(f(g=gp, p=p)["ks"]) - np.array(f(g=gm, p=p)["ks"])).ravel() / (2 * h)
    assert np.all(np.isfinite(dks))
    scale = np.maximum(np.max(np.abs(fd), axis=1, keepdims=True), 1e-6)  # per quantity (floor 1e-6)
    assert np.max(np.abs(dks - fd) / scale) <= 1e-5


def test_ks_rho_is_part_of_the_key_and_checked():
    sc = resolve_scenario("paper", 0.01)
    cfg = loop_config(sc, "pd", "sampled", "rk", 4)
    a, b = KernelSpec(sc, cfg, ks_rho=200.0), KernelSpec(sc, cfg, ks_rho=100.0)
    assert a != b and a.structure() == a
    with pytest.raises(Exception, match="ks_rho"):
        KernelSpec(sc, cfg, ks_rho=0.0)
    # plants of one structure share the key; another reference or horizon does not
    m = with_overrides(sc, {"m": 9.0, "fb_amplitude": 0.0})
    assert KernelSpec(m, cfg, param_input=True).structure() == KernelSpec(sc, cfg, param_input=True).structure()
    r = with_overrides(sc, {"yd_amplitude": 0.5})
    assert KernelSpec(r, cfg, param_input=True).structure() != KernelSpec(sc, cfg, param_input=True).structure()


def test_metrics_kernel_reports_max_abs_current_as_simulate():
    """i_absmax of the metrics kernel == simulate's max |current| (rk): a finished PD run and one that stops."""
    for g in ([45.0, 14.0], [500.0, 0.01]):
        sp = spec("pd", 0.5, kind="metrics")
        stats = outputs(vm_kernel(sp), g)[0].ravel()
        r = simulate("paper", "pd", g, integrator="rk", substeps=4, horizon=0.5)
        assert stats[fastpath.METRIC_NAMES.index("i_absmax")] == pytest.approx(r.metrics.max_abs_current, rel=1e-14)


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
def test_compiled_param_input_adrc_objective_matches_the_vm():
    """The tuner's call: ``kernel(KernelSpec(sc, cfg, "objective", sens, param_input=True))(g=, p=)``,
    ADRC with 7 gains over 0.05 s on the perturbed plant: compiled == VM to 1e-10 (floor 1e-12)."""
    sc = member(0.05).with_horizon(0.05)
    sp = KernelSpec(sc, loop_config(sc, "adrc", "sampled", "rk", 4), "objective", tuple(range(1, 8)),
                    param_input=True)
    comp, vm = kernel(sp), vm_kernel(sp)
    assert comp.class_name() == "External"
    p = parameter_vector(sc)
    for name, a, b in zip(comp.name_out(), outputs(comp, ADRC_G, p), outputs(vm, ADRC_G, p)):
        assert a.shape == b.shape and rel(a, b, 1e-12) <= 1e-10, name
    out = comp(g=ADRC_G, p=p)
    assert out["ks"].shape == (8, 1) and out["dks"].shape == (8, 7) and out["qmax"].shape == (8, 1)


@pytest.mark.parametrize("controller, g, sens", [("pd", PD_G, (0, 1)), ("adrc", ADRC_G, tuple(range(1, 8)))])
def test_path_kernel_is_the_closed_loop_trajectory_and_compiled_gives_the_vms_bits(controller, g, sens):
    """``path_kernel`` (the per-sample rows of ``DesignProblem.path_values``) over 0.1 s on the perturbed plant:
    its value rows are y, P1, P2 of the plain closed_loop trajectory (no kernel involved) to 1e-12, its
    sensitivity rows central differences of that trajectory, its other outputs the objective kernel's own (J,
    ks, their gradients) bit for bit, and the compiled entry of the kernel's shared object gives the virtual
    machine's bits."""
    sc = member(0.1).with_horizon(0.1)
    sp = KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", 4), "objective", sens, param_input=True)
    p = parameter_vector(sc)
    vm_out = fastpath.path_kernel(sp, compiled=False)(g=g, p=p)
    vm = np.array(vm_out["Z"])
    whole = fastpath.kernel(sp, compiled=False)(g=g, p=p)
    assert set(vm_out) == {"Z"} | set(whole)
    for name in whole:
        assert np.array_equal(np.array(vm_out[name]), np.array(whole[name])), name
    ns, N = len(sens), sc.n_samples
    assert vm.shape == (3 * (1 + ns), N)

    def trajectory(gains):
        X, _ = closed_loop(sp.cfg)(initial_loop_state(sc, sp.cfg), gains, p)
        return np.array(X)[list(fastpath.PATH_STATES)]

    X = trajectory(g)
    np.testing.assert_allclose(vm[:3], X, rtol=1e-12, atol=0)
    for j, k in enumerate(sens):
        h = 1e-6 * abs(g[k])
        up, down = (trajectory([gi + s * h * (i == k) for i, gi in enumerate(g)]) for s in (1, -1))
        fd = (up - down) / (2 * h)
        scale = np.abs(fd).max(axis=1, keepdims=True)
        assert np.max(np.abs(vm[3 * (1 + j):3 * (2 + j)] - fd) / scale) <= 1e-5, (controller, k)
    if HAVE_CC:
        comp = fastpath.path_kernel(sp)
        assert comp.class_name() == "External"
        got = comp(g=g, p=p)
        assert np.array_equal(np.array(got["Z"]), vm)
        main = fastpath.kernel(sp)(g=g, p=p)
        for name in whole:
            assert np.array_equal(np.array(got[name]), np.array(main[name])), name
            assert np.array_equal(np.array(got[name]), np.array(whole[name])), name


# ------------------------------------------------------------- substeps chosen per sample (adaptive)
TUNED_PD = [47.55887950567462, 14.725616478520319]  # rides Ps: needs 8 uniform RK4 steps for 1e-6


def adaptive_spec(controller, horizon, kind="metrics", sens=(), tol=1e-7, n0=1, scenario="paper", param_input=False):
    sc = resolve_scenario(scenario, horizon)
    return KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", n0), kind, tuple(sens), "auto", param_input,
                      substep_tol=tol)


def test_adaptive_kernel_reaches_cvodes_where_uniform_rk4_does_not():
    """Table II ADRC up to its stop (V2 -> 0 at 0.163 s, horizon 0.2 s): uniform RK4 x8 stops one sample
    early (MAE off by 3e-4); the adaptive kernel (n0 = 1, tol 1e-7) stops at CVODES's sample and its MAE
    agrees with CVODES at rtol 1e-10 to 1e-6 (measured 9e-9), refining to >= 64 substeps near the stop."""
    ref = simulate("paper", "adrc", None, integrator="cvodes", rtol=1e-10, atol=1e-10, horizon=0.2)
    assert ref.status == "invalid"
    out = kernel(adaptive_spec("adrc", 0.2))(g=gains_vector(make_gains("adrc")))
    st = np.array(out["stats"]).ravel()
    names = fastpath.METRIC_NAMES
    assert int(st[names.index("n_valid")]) == len(ref.t) - 1 and st[names.index("stop_reason")] == 1
    assert abs(1e3 * st[1] / st[2] / ref.metrics.mae_mm - 1) <= 1e-6
    uni = simulate("paper", "adrc", None, integrator="rk", substeps=8, horizon=0.2)
    assert len(uni.t) != len(ref.t) or abs(uni.metrics.mae_mm / ref.metrics.mae_mm - 1) > 1e-5
    assert float(out["substeps"]) > 2 * 200 + 64  # more than the minimum 2 per sample: it refined


@pytest.mark.parametrize("controller, horizon, g, sens", [("pd", 0.3, TUNED_PD, (0, 1)),
                                                          ("adrc", 0.05, ADRC_G, tuple(range(1, 8)))])
def test_adaptive_compiled_equals_vm_and_objective_agrees_with_metrics(controller, horizon, g, sens):
    """The C driver and the Python-loop VM give the same numbers (1e-10, floor 1e-12) and the same
    substep total; the objective kernel makes the metrics kernel's choices (same J, same substeps)."""
    for kind, s in (("metrics", ()), ("objective", sens)):
        sp = adaptive_spec(controller, horizon, kind, s)
        comp, vm = kernel(sp), vm_kernel(sp)
        if HAVE_CC:
            assert comp.class_name() == "External"
        a, b = comp(g=g), vm(g=g)
        assert float(a["substeps"]) == float(b["substeps"])
        for name in comp.name_out():
            assert rel(np.array(a[name]), np.array(b[name]), 1e-12) <= 1e-10, name
    m = kernel(adaptive_spec(controller, horizon))(g=g)
    o = kernel(adaptive_spec(controller, horizon, "objective", sens))(g=g)
    assert float(m["substeps"]) == float(o["substeps"])
    assert float(m["stats"][0]) == pytest.approx(float(o["J"]), rel=1e-14)


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
@pytest.mark.parametrize("controller, horizon, g", [("pd", 0.3, TUNED_PD), ("adrc", 0.2, None)])
def test_adaptive_metrics_kernel_sharing_the_first_stage_gives_the_vms_bits(controller, horizon, g):
    """The compiled metrics kernel evaluates the first RK4 stage once per sample for all its passes
    (``ad_k1``, ``ad_trial1``); the VM steps every substep with ``ad_trial``. Same bits, on the tuned PD
    and on Table II's ADRC up to its stop (where samples refine to 64 substeps and more)."""
    g = gains_vector(make_gains("adrc")) if g is None else g
    sp = adaptive_spec(controller, horizon)
    comp, vm = kernel(sp), vm_kernel(sp)
    assert comp.class_name() == "External"
    a, b = comp(g=g), vm(g=g)
    assert float(a["substeps"]) == float(b["substeps"]) > 2 * round(horizon / sp.cfg.Ts)  # some samples refined
    x, y = np.array(a["stats"], float).ravel(), np.array(b["stats"], float).ravel()
    assert np.array_equal(x.view(np.int64), y.view(np.int64))


def test_first_stage_substep_is_the_substep_bit_for_bit():
    """``ad_trial1(x, i, t, h, ad_k1(x, i, t))`` == ``ad_trial(x, i, t, h)`` in every bit, on states near
    the valve's and the chambers' edges (P at Ps and Pr, a chamber nearly empty, i of both signs)."""
    from ehss_sym import adaptive

    fns = adaptive.adaptive_functions(adaptive_spec("pd", 0.01).structure())["fns"]
    par = resolve_scenario("paper", 0.01).params
    rng = np.random.default_rng(3)
    for _ in range(200):
        x = [rng.uniform(-0.99, 0.99) * par.stroke, rng.normal(0, 0.5),
             rng.choice([par.Ps, par.Pr, rng.uniform(par.Pr, par.Ps)]), rng.choice([par.Ps, par.Pr, rng.uniform(par.Pr, par.Ps)])]
        i, t, h = rng.normal(0, 2), rng.uniform(0, 5), 1e-3 / rng.choice([1, 2, 8, 64])
        full = np.array(fns["trial"](x, i, t, h), float).ravel()
        split = np.array(fns["trial1"](x, i, t, h, fns["k1"](x, i, t)), float).ravel()
        assert np.array_equal(full.view(np.int64), split.view(np.int64))


@pytest.mark.parametrize("controller, horizon, g, sens", [("pd", 0.3, TUNED_PD, (0, 1)),
                                                          ("adrc", 0.1, ADRC_G, tuple(range(1, 8)))])
def test_adaptive_gradients_are_the_exact_derivative_of_the_discretisation(controller, horizon, g, sens):
    """dJ, dc, dks of the adaptive objective kernel (PD: forward directions; ADRC: stage Jacobians)
    against central FD of the same kernel's J, c, ks in log-gain. The substep choice makes the
    discretisation piecewise smooth (J jumps by ~5e-7 relative where a sample's count switches,
    measured on this PD case at +-1e-5), so h = 1e-7 and each FD is checked to straddle no switch
    (second difference of J below 1e-10 relative); FD rounding ~1e-16 |J| / h, so tol 1e-5 relative to
    each quantity's largest entry (floor 1e-6)."""
    f = kernel(adaptive_spec(controller, horizon, "objective", sens, param_input=True, scenario=member(horizon)))
    p = parameter_vector(member(horizon).with_horizon(horizon))
    out = f(g=g, p=p)
    gs = np.array([g[k] for k in sens])
    h = 1e-7
    runs = []
    for j, k in enumerate(sens):
        gp, gm = list(g), list(g)
        gp[k] *= np.exp(h)
        gm[k] *= np.exp(-h)
        op, om = f(g=gp, p=p), f(g=gm, p=p)
        J0, Jp, Jm = float(out["J"]), float(op["J"]), float(om["J"])
        assert abs(Jp + Jm - 2 * J0) <= 1e-10 * J0, f"a substep switch within +-h of gain {k}"
        runs.append((op, om))
    for name, dname in (("J", "dJ"), ("c", "dc"), ("ks", "dks")):
        d = np.array(out[dname]).reshape(-1, len(sens)) * gs
        fd = np.column_stack([(np.array(op[name]) - np.array(om[name])).ravel() / (2 * h) for op, om in runs])
        scale = np.maximum(np.max(np.abs(fd), axis=1, keepdims=True), 1e-6)
        assert np.max(np.abs(d - fd) / scale) <= 1e-5, name


def test_adaptive_rejects_the_continuous_mode_and_bad_tolerances():
    sc = resolve_scenario("paper", 0.01)
    with pytest.raises(Exception, match="sampled"):
        KernelSpec(sc, loop_config(sc, "pd", "continuous", "rk", 1), substep_tol=1e-7)
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(Exception, match="substep_tol"):
            KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 1), substep_tol=bad)


def _open_loop_current(sc):
    """A held current that moves the piston +-0.15 m and the pressures to within 0.1 MPa of Pr and Ps
    (7 A amplitude: the domain is left)."""
    t = np.arange(sc.n_samples) * sc.Ts
    return 6.0 * np.sin(2 * np.pi * 3.0 * t) + 2.0 * np.sign(np.sin(2 * np.pi * 7.0 * t))


def test_open_loop_step_doubling_is_uniform_rk4_when_no_sample_refines():
    """A tolerance that every sample meets at once: each sample is the 2 n0-substep RK4 pass, i.e. the
    uniform RK4 of ``simulate_open_loop`` with 2 n0 substeps (to rounding)."""
    from ehss_sym.adaptive import open_loop_states
    from tuning.ocp import simulate_open_loop

    sc = resolve_scenario("paper", 0.2)
    cur = _open_loop_current(sc)
    X, total = open_loop_states(sc, cur, tol=1e300, n0=2)
    assert total == 4 * sc.n_samples
    ref = simulate_open_loop(sc, cur, integrator="rk", substeps=4)
    np.testing.assert_allclose(X, ref.X, rtol=1e-12, atol=1e-9)


def test_open_loop_step_doubling_reaches_cvodes_and_refines_where_uniform_rk4_is_off():
    """Against CVODES at rtol 1e-12: the step-doubling run at tol 1e-11 refines some samples and is within
    1e-9 of the stroke and of Ps - Pr everywhere; RK4 with one step per sample is not (2e-8)."""
    from ehss_sym.adaptive import open_loop_states
    from tuning.ocp import simulate_open_loop

    sc = resolve_scenario("paper", 0.2)
    cur = _open_loop_current(sc)
    ref = simulate_open_loop(sc, cur, rtol=1e-12, atol=1e-12)
    assert ref.domain.status == "ok"
    scale = np.array([sc.params.stroke, sc.params.stroke, sc.params.Ps - sc.params.Pr, sc.params.Ps - sc.params.Pr])
    X, total = open_loop_states(sc, cur, tol=1e-11)
    coarse = simulate_open_loop(sc, cur, integrator="rk", substeps=1)
    err = np.max(np.abs(X - ref.X)[:, [0, 2, 3]] / scale[[0, 2, 3]])
    err1 = np.max(np.abs(coarse.X - ref.X)[:, [0, 2, 3]] / scale[[0, 2, 3]])
    assert err < 1e-9 < err1, (err, err1)
    assert total > 2 * sc.n_samples


@pytest.mark.parametrize("controller, horizon, g, sens", [("pd", 0.2, PD_G, (0, 1)),
                                                          ("adrc", 0.05, ADRC_G, tuple(range(1, 8)))])
def test_ks_rho_none_drops_the_aggregates_and_keeps_the_rest(controller, horizon, g, sens):
    """ks_rho=None: outputs J, c, dJ, dc only, equal to the default kernel's (1e-13 relative, floor 1e-12),
    uniform and adaptive."""
    for tol in (None, 1e-7):
        sc = resolve_scenario("paper", horizon)
        cfg = loop_config(sc, controller, "sampled", "rk", 4 if tol is None else 1)
        a = kernel(KernelSpec(sc, cfg, "objective", sens, substep_tol=tol))(g=g)
        f = kernel(KernelSpec(sc, cfg, "objective", sens, ks_rho=None, substep_tol=tol))
        assert [n for n in f.name_out() if n != "substeps"] == ["J", "c", "dJ", "dc"]
        b = f(g=g)
        for n in ("J", "c", "dJ", "dc"):
            assert rel(np.array(b[n]), np.array(a[n]), 1e-12) <= 1e-13, n


@pytest.mark.skipif(not HAVE_CC, reason="needs a C compiler")
@pytest.mark.parametrize("tol", [None, 1e-7])
def test_metrics_early_exit_changes_no_bit(fresh, monkeypatch, tol):
    """EARLY_EXIT: Table II's ADRC stops at 0.16 s; the compiled metrics kernels that stop stepping it
    there (folded and param_input, fixed and adaptive substeps) give every output bit for bit as the
    kernels that step all 500 samples, and so does a PD run that never stops. The truth is the same
    kernel without the exit (the frozen plant keeps y exactly, so the surrogate's tail is the same sum)."""
    sc = resolve_scenario("paper", 0.5)
    runs = {"adrc": [1.0, 1e6, 2000.0, 300.0, 3e4, 1e6, 2500.0, 100.0], "pd": [47.6, 14.7]}
    outs = {}
    for ee in (True, False):
        monkeypatch.setattr(fastpath, "EARLY_EXIT", ee)
        fastpath.clear_kernel_cache()
        for ctrl, g in runs.items():
            cfg = loop_config(sc, ctrl, "sampled", "rk", 1 if tol else 2, 1e-8, 1e-10)
            for pin in (False, True):
                sp = KernelSpec(sc, cfg, "metrics", param_input=pin, substep_tol=tol)
                src = fastpath.kernel_source(sp) if tol is None else adaptive.kernel_source(sp)
                assert (f"{sp.structure().label}_tail(a, r" in src) == ee
                res = kernel(sp)(**({"g": g, "p": parameter_vector(sc)} if pin else {"g": g}))
                outs[(ee, ctrl, pin)] = [np.array(v, float) for v in res.values()]
    fastpath.clear_kernel_cache()
    for ctrl in runs:
        for pin in (False, True):
            for a, b in zip(outs[(True, ctrl, pin)], outs[(False, ctrl, pin)]):
                assert np.array_equal(a, b, equal_nan=True)
    n_valid = fastpath.METRIC_NAMES.index("n_valid")
    assert outs[(True, "adrc", False)][0].ravel()[n_valid] < 200 < sc.n_samples
    assert outs[(True, "pd", False)][0].ravel()[n_valid] == sc.n_samples
