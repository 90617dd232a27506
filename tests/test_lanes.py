"""SIMD lanes (ehss_sym.lanes): every lane gives the scalar kernel's numbers, bit for bit.

Truth: CasADi's own C of the same Functions, compiled as the scalar fast path compiles it (one run
per call), on runs that finish, stop at the stroke, leave the domain and go non-finite, and on
edge values of every operation the rewriter translates (signed zeros, NaN, infinities)."""
import casadi as ca
import numpy as np
import pytest

from ehss_sym import batch, fastpath, lanes
from ehss_sym.fastpath import KernelSpec, kernel
from ehss_sym.plant import P_NAMES, parameter_vector
from ehss_sym.scenario import load_scenario
from ehss_sym.simulation import loop_config

pytestmark = pytest.mark.skipif(fastpath.find_compiler() is None, reason="needs a C compiler")


def same_bits(a, b) -> bool:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and bool(np.all((a.view(np.int64) == b.view(np.int64)) | (np.isnan(a) & np.isnan(b))))


GAINS = {
    # paper, tuned-like, stroke stop, leaves the domain / stops, non-finite (i = inf), NaN gain, negative gain
    "pd": [[2.0, 0.06], [47.6, 14.7], [1e4, 1e3], [500.0, 0.01], [1e300, 1.0], [np.nan, 1.0], [-50.0, 1.0]],
    "adrc": [[1, 1e6, 2000, 300, 3e4, 1e6, 2500, 100], [1, 190.6, 12.6, 11.3, 20.0, 0.58, 84620, 559],
             [1, 1e8, 1e5, 3000, 3e6, 1e9, 1e7, 1e5], [1000, 1, 0.1, 1, 1, 0.01, 0.01, 0.01],
             [0.5, 228, 18.7, 1103, 5803, 1.0, 15673, 3369]],
}


@pytest.mark.parametrize("ctrl", ["pd", "adrc"])
@pytest.mark.parametrize("substeps", [1, 8])
def test_lane_kernel_gives_the_scalar_kernels_bits(ctrl, substeps):
    sc = load_scenario("paper")
    spec = KernelSpec(sc, loop_config(sc, ctrl, "sampled", "rk", substeps), "metrics")
    G = np.array(GAINS[ctrl], float).T  # not a multiple of LANES: the last block is padded
    scalar = np.array(kernel(spec).map(G.shape[1])(G))
    assert lanes.lane_kernel(spec) is not None
    laned = np.array(lanes.lane_map(spec, G.shape[1])(G))
    assert same_bits(laned, scalar)
    reasons = set(scalar[3])
    assert 0.0 in reasons and 1.0 in reasons  # runs that finish and runs that stop are both covered
    if ctrl == "pd":
        assert 2.0 in reasons  # and non-finite runs


@pytest.mark.parametrize("ctrl", ["pd", "adrc"])
@pytest.mark.parametrize("plant, mode", [("full", "continuous"), ("reduced", "sampled")])
def test_lane_kernel_on_the_other_plant_and_mode(ctrl, plant, mode):
    """The reduced plant (no chambers: no early exit) and the continuous-time controller."""
    from dataclasses import replace

    sc = replace(load_scenario("paper"), plant=plant)
    spec = KernelSpec(sc, loop_config(sc, ctrl, mode, "rk", 2), "metrics")
    G = np.array(GAINS[ctrl], float).T
    scalar = np.array(kernel(spec).map(G.shape[1])(G))
    laned = np.array(lanes.lane_map(spec, G.shape[1])(G))
    assert same_bits(laned, scalar)


@pytest.mark.parametrize("ctrl", ["pd", "adrc"])
@pytest.mark.parametrize("param_input", [False, True])
def test_adaptive_lane_kernel_gives_the_scalar_kernels_bits(ctrl, param_input):
    """Step doubling per lane: each lane's substep counts (output ``substeps``) and states are its own."""
    sc = load_scenario("paper")
    spec = KernelSpec(sc, loop_config(sc, ctrl, "sampled", "rk", 1), "metrics", substep_tol=5e-8,
                      param_input=param_input)
    G = np.array(GAINS[ctrl], float).T
    n = G.shape[1]
    args = [G]
    if param_input:
        rng = np.random.default_rng(5)
        P = np.tile(np.asarray(parameter_vector(sc), float)[:, None], (1, n))
        P[P_NAMES.index("m")] *= 1 + 0.2 * rng.uniform(-1, 1, n)
        args.append(P)
    scalar = [np.array(v) for v in kernel(spec).map(n).call(args)]
    laned = [np.array(v) for v in lanes.lane_map(spec, n).call(args)]
    assert len(laned) == 2 and all(same_bits(a, b) for a, b in zip(laned, scalar))
    assert len(set(scalar[1].ravel())) > 2  # the lanes did take different substep counts


def test_lane_kernel_with_plants_as_inputs():
    """param_input: one plant per lane (the Monte Carlo and robust-member path), including blocks whose
    lanes share the disturbance frequency (the equal-argument shortcut of the lane sin) and not."""
    sc = load_scenario("paper")
    spec = KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 2), "metrics", param_input=True)
    rng = np.random.default_rng(3)
    n = 10
    P = np.tile(np.asarray(parameter_vector(sc), float)[:, None], (1, n))
    P *= 1 + 0.2 * rng.uniform(-1, 1, P.shape) * (np.arange(len(P_NAMES)) != P_NAMES.index("fb_freq"))[:, None]
    P[P_NAMES.index("fb_freq"), 8:] *= 1.3  # the last block: lanes with different frequencies
    G = np.tile(np.array([[47.6], [14.7]]), (1, n)) * (1 + 0.1 * rng.uniform(-1, 1, (2, n)))
    scalar = np.array(kernel(spec).map(n)(G, P))
    laned = np.array(lanes.lane_map(spec, n)(G, P))
    assert same_bits(laned, scalar)


def test_evaluate_batch_is_the_same_with_and_without_lanes(monkeypatch):
    sc = load_scenario("paper")
    spec = KernelSpec(sc, loop_config(sc, "adrc", "sampled", "rk", 2), "metrics")
    rng = np.random.default_rng(0)
    G = (np.array(GAINS["adrc"][1])[:, None] * 10 ** rng.uniform(-0.3, 0.3, (8, 70)))
    batch.batch_function.cache_clear()
    with_lanes = batch.evaluate_batch(spec, G, workers=1)
    monkeypatch.setattr(lanes, "ENABLED", False)
    batch.batch_function.cache_clear()
    without = batch.evaluate_batch(spec, G, workers=1)
    batch.batch_function.cache_clear()
    assert same_bits(with_lanes, without)
    assert np.any(with_lanes[3] == 1) and np.any(with_lanes[3] == 0)


EDGE = [0.0, -0.0, 1.0, -1.0, 2.5, -2.5, 1e-300, -1e-300, 1e300, np.inf, -np.inf, np.nan]


def _edge_function() -> ca.Function:
    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    outs = [ca.fmax(x, y), ca.fmin(x, y), ca.fabs(x), ca.sqrt(x), ca.sin(x), ca.cos(y), ca.exp(x), ca.log(y),
            ca.tanh(x), x**2, x < y, x <= y, x == y, x != y, ca.logic_and(x, y), ca.logic_or(x, y),
            ca.logic_not(x), -x, x / y, x - y, ca.if_else(x < y, x, y), ca.if_else(x > 0, y, 0), 3 * x + 2,
            ca.sign(x), x - np.inf]
    return ca.Function("edge", [x, y], [ca.vertcat(*outs)], ["x", "y"], ["out"])


def test_every_translated_operation_matches_casadis_c_on_edge_values():
    f = _edge_function()
    xs, ys = np.meshgrid(EDGE, EDGE)
    X, Y = xs.ravel(), ys.ravel()
    n = len(X)  # 144, a multiple of LANES
    cg = ca.CodeGenerator("edge_scalar", {"with_header": False, "with_export": True})
    cg.add(f)
    compiler = fastpath.find_compiler()
    scalar_f = ca.external("edge", str(fastpath.build_shared("edge", cg.dump(), compiler)))
    scalar = np.array(scalar_f.map(n)(X[None, :], Y[None, :]))
    name = f"edge_l{lanes.LANES}"
    lane_f = ca.external(name, str(fastpath.build_shared(name, lanes.function_source(f, name), compiler)))
    laned = np.array(lane_f.map(n // lanes.LANES)(X[None, :], Y[None, :]))
    assert same_bits(laned, scalar)
    # the sign of zero survives (fmax(-0, +0) = -0 in glibc: the first argument on a tie)
    assert np.array_equal(np.signbit(laned), np.signbit(scalar))


def test_remembered_sin_gives_the_librarys_bits_through_collisions_and_repeats():
    """``memo_sin`` keeps 256 arguments by bit pattern: 4000 arguments (colliding in its table, repeated
    within and across calls, signed zeros, NaN, infinities, huge) give CasADi's C sin bit for bit."""
    x = ca.SX.sym("x")
    f = ca.Function("msin", [x], [ca.sin(x)], ["x"], ["out"])
    rng = np.random.default_rng(7)
    base = np.concatenate([rng.uniform(0, 5, 900), 2 * np.pi * rng.uniform(0, 5, 80), EDGE, [1e22, -1e22]])
    X = np.concatenate([base, rng.choice(base, 4000 - len(base))])  # every value again, in another order
    assert len(X) % lanes.LANES == 0
    cg = ca.CodeGenerator("msin_scalar", {"with_header": False, "with_export": True})
    cg.add(f)
    compiler = fastpath.find_compiler()
    scalar_f = ca.external("msin", str(fastpath.build_shared("msin", cg.dump(), compiler)))
    scalar = np.array(scalar_f.map(len(X))(X[None, :]))
    name = f"msin_l{lanes.LANES}"
    source = lanes.function_source(f, name)
    assert "memo_sin" in source
    lane_f = ca.external(name, str(fastpath.build_shared(name, source, compiler)))
    for _ in range(2):  # the second call starts with the table the first left
        assert same_bits(np.array(lane_f.map(len(X) // lanes.LANES)(X[None, :])), scalar)
    neg0 = np.flatnonzero((X == 0) & np.signbit(X))
    assert len(neg0) and np.all(np.signbit(scalar[0, neg0]))  # sin(-0) = -0, not the table's +0


def test_uniform_values_stay_scalar():
    """Statements fed only by the sample time and constants are computed once, as scalars."""
    t, z = ca.SX.sym("t"), ca.SX.sym("z")
    f = ca.Function("u", [z, t], [z * ca.sin(2 * t) + 1], ["z", "t"], ["out"])
    code = "\n".join(lanes.translate(lanes._function_body(f), uniform_args=(1,)))
    assert "v_sin" not in code and "sin(" in code


def test_an_unknown_statement_falls_back_to_the_scalar_kernel(monkeypatch, capsys):
    x = ca.SX.sym("x")
    with pytest.raises(lanes.LaneError, match="cannot rewrite"):
        lanes.translate(lanes._function_body(ca.Function("a", [x], [ca.atan2(x, 2 * x)])))

    def refuse(statements, uniform_args=()):
        raise lanes.LaneError("cannot rewrite CasADi's statement 'a0=foo(a1);' for lanes")

    monkeypatch.setattr(lanes, "translate", refuse)
    lanes._lane_kernel.cache_clear()
    sc = load_scenario("paper")
    spec = KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 3), "metrics")
    assert lanes.lane_kernel(spec) is None
    G = np.array(GAINS["pd"][:4], float).T
    batch.batch_function.cache_clear()
    out = np.array(batch.batch_function(spec, 4)(G))
    batch.batch_function.cache_clear()
    lanes._lane_kernel.cache_clear()
    assert same_bits(out, np.array(kernel(spec).map(4)(G)))
    assert "batches use the scalar kernel" in capsys.readouterr().err


@pytest.mark.parametrize("derivatives", [True, False])
def test_robust_members_through_lanes_give_the_scalar_kernels_values(monkeypatch, derivatives):
    """DesignProblem.member_values over 6 members of the practical set and, between them, one on a move
    (another structure: its own kernel): blocks of 4 and 2 lanes and a block of one, put back in the
    members' order; the same J, c and gradients as each member through the scalar kernel (lanes off)."""
    from tuning.problem import DesignProblem
    from tuning.space import SearchSpace
    from tuning.uncertainty import load_uncertainty, move_scenario, sample
    from ehss_sym.gains import default_gains, gains_vector
    from ehss_sym.margins import DesignMargins

    sc = load_scenario("paper")
    cfg = loop_config(sc, "adrc", "sampled", "rk", 2)
    space = SearchSpace.build("adrc", ["k1", "k2", "beta1", "beta2", "beta3", "Kp", "Kd"],
                              gains_vector(default_gains("adrc")), {})
    drawn = sample(sc, load_uncertainty("practical", sc), 5, seed=4)
    members = (sc, *drawn[:2], move_scenario(drawn[2], 0.4, 0.75), *drawn[2:])
    u = np.full(space.n, 0.45)
    prob = DesignProblem(space, cfg, members, DesignMargins(pressure=0.05, stroke_mm=5.0))
    laned = prob.member_values(u, derivatives=derivatives)
    assert lanes.lane_kernel(prob._spec(0, derivatives)) is not None
    assert prob._spec(3, derivatives) != prob._spec(0, derivatives)
    monkeypatch.setattr(lanes, "ENABLED", False)
    alone = [prob.member_values(u, [m], derivatives=derivatives) for m in range(len(members))]  # one by one
    for field in ("J", "c", "qmax", "ks") + (("dJ", "dc") if derivatives else ()):
        assert same_bits(getattr(laned, field), np.concatenate([getattr(v, field) for v in alone])), field
    assert np.all(np.isfinite(laned.J)) and len(set(laned.J)) == len(members)
