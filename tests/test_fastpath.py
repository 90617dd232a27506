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

from ehss_sym import fastpath
from ehss_sym.closedloop import closed_loop, sample_times
from ehss_sym.fastpath import CONSTRAINT_NAMES, STATS, KernelSpec, kernel, vm_kernel
from ehss_sym.plant import parameter_vector
from ehss_sym.simulation import initial_loop_state, loop_config, resolve_scenario
from tuning.bandwidth import adrc_from_bandwidths
from ehss_sym.gains import gains_vector

HAVE_CC = fastpath.find_compiler() is not None


def spec(controller: str, horizon: float, kind: str = "objective", sens=(), method: str = "auto") -> KernelSpec:
    sc = resolve_scenario("paper", horizon)
    return KernelSpec(sc, loop_config(sc, controller, "sampled", "rk", 4, 1e-8, 1e-10), kind, tuple(sens), method)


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


def outputs(f, g) -> list[np.ndarray]:
    return [np.array(v, float) for v in f(g)] if f.n_out() > 1 else [np.array(f(g), float)]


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
    for name, a, b in zip(("J", "c", "dJ", "dc"), outputs(comp, PD_G), outputs(vm, PD_G)):
        assert rel(a, b, 1e-12) <= 1e-10, name


@pytest.mark.parametrize("controller, horizon, g", [("pd", 0.2, PD_G), ("adrc", 0.05, ADRC_G)])
def test_kernel_values_equal_plain_closed_loop_and_gradients_match_central_fd(controller, horizon, g):
    """VM kernel: J, c equal the plain closed_loop trajectory's (1e-12); dJ, dc (every gain but ADRC's b0,
    chain rule to log-gains) match central FD of the plain trajectory (h = 1e-5, tol 1e-5, floor 1e-6)."""
    sens = (0, 1) if controller == "pd" else tuple(range(1, 8))
    sp = spec(controller, horizon, sens=sens)
    J, c, dJ, dc = outputs(vm_kernel(sp), g)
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
    kernel.cache_clear()
    yield cache, work
    kernel.cache_clear()


@pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is compiled")
def test_second_build_hits_the_disk_cache_and_writes_nothing_else(fresh):
    """First build compiles once into $EHSS_CACHE_DIR; a second (in-process cache cleared) loads the same
    .so without compiling. Only the .so and its digest file are left in the cache, nothing in the cwd."""
    cache, work = fresh
    sp = spec("pd", 0.01, kind="metrics")
    c0, h0 = STATS.compiles, STATS.cache_hits
    a = outputs(kernel(sp), PD_G)
    assert (STATS.compiles, STATS.cache_hits) == (c0 + 1, h0)
    kernel.cache_clear()
    b = outputs(kernel(sp), PD_G)
    assert (STATS.compiles, STATS.cache_hits) == (c0 + 1, h0 + 1)
    np.testing.assert_array_equal(a[0], b[0])
    files = sorted(p.name for p in cache.iterdir())
    assert len(files) == 2 and files[0].endswith(".so") and files[0].startswith(sp.label), files
    assert files[1] == files[0] + ".sha256"  # the digest file checked before every load
    assert list(work.iterdir()) == []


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
