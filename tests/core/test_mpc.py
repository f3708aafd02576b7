"""The nonlinear MPC (`mpc`): its unconstrained limit against an independent Riccati solution,
the voltage limit, swing-up and balance in closed loop, RTI against ipopt, failure handling and
its options."""

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from clitools import ctrlbox

from ctrlbox import FurutaModel
from ctrlbox.controllers import ControlContext, ControllerError, HandoverSupervisor
from ctrlbox.controllers.mpc import MPCController
from ctrlbox.loop import LoopConfig, run
from ctrlbox.registry import make_controller, target_class
from ctrlbox.targets.base import TargetConfig
from ctrlbox.tasks import get_task

DT = 0.004
UPRIGHT = np.array([0.0, np.pi, 0.0, 0.0])


@pytest.fixture(scope="module")
def model():
    return FurutaModel()


@pytest.fixture(scope="module")
def ctx(model):
    return ControlContext(model=model, dt=DT)


def dare_gain(model, Q, R, dt):
    """The discrete LQR gain from scipy: the MPC's unconstrained small-deviation limit."""
    A, B = model.linearize(UPRIGHT, 0.0)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, np.eye(4), np.zeros((4, 1))), dt, "zoh")
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    return np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad).ravel()


def run_task(controller, model, task, episodes, steps=None):
    spec = get_task(task)
    target = target_class("sim")(model, spec.dt, TargetConfig(seed=0))
    cfg = LoopConfig(episodes=episodes, batch_size=episodes, seed=0, horizon=steps)
    return run(target, controller, spec, cfg)


@pytest.mark.parametrize(("substeps", "rtol"), [(4, 1e-3), (1, 2e-2)])
def test_first_command_near_upright_is_the_discrete_lqr(model, ctx, substeps, rtol):
    # Quadratic cost, no active constraint, the Riccati solution as terminal cost: for small
    # deviations the first command is -K e with K the discrete LQR at the shooting interval.
    # The reference is scipy's DARE on the zero-order-hold plant; the residual is the MPC's
    # RK4 step (one per 20 ms interval, or four) and the plant's nonlinearity at 0.01 rad.
    mpc = MPCController(ctx, substeps=substeps, warmup_iter=20)
    o = mpc.options
    K = dare_gain(model, np.diag(o.Q), np.array([[o.R]]), o.dt)
    rng = np.random.default_rng(1)
    for _ in range(4):
        e = rng.normal(size=4) * 0.01 * np.array([1, 1, 3, 3])
        mpc.reset(1)
        u = mpc(UPRIGHT + e)[0]
        assert u == pytest.approx(-K @ e, rel=rtol, abs=1e-5)
    assert mpc.stats()["mpc_fallbacks"] == 0


def test_rti_and_ipopt_agree_near_convergence(ctx):
    # RTI iterated at one state converges to the NLP's KKT point that ipopt finds; one case
    # inside the voltage limit, one with it active, one with both it and large rates.
    ipopt = MPCController(ctx, solver="ipopt")
    rti = MPCController(ctx, warmup_iter=40)
    deviations = [[0.05, 0.05, 0, 0], [0, 0.25, 0, 0], [0.3, -0.3, 1, -2]]
    cases = [UPRIGHT + np.array(d) for d in deviations]
    for x in cases:
        ipopt.reset(1)
        rti.reset(1)
        u_ipopt, u_rti = ipopt(x)[0], rti(x)[0]
        assert u_rti == pytest.approx(u_ipopt, abs=1e-6)
        np.testing.assert_allclose(rti.plans[0], ipopt.plans[0], atol=1e-3)
    assert abs(u_ipopt) == pytest.approx(5.0)  # the last cases saturate
    for c in (ipopt, rti):
        assert c.stats()["mpc_fallbacks"] == c.stats()["mpc_unconverged"] == 0


def test_command_and_plan_never_exceed_the_voltage_limit(ctx):
    mpc = MPCController(ctx, horizon=20, warmup_iter=3)
    rng = np.random.default_rng(2)
    # Anywhere in the task's box, including far from upright and fast.
    X = rng.uniform(-1, 1, size=(12, 4)) * np.array([1.5, 4 * np.pi, 20.0, 30.0])
    mpc.reset(len(X))
    for _ in range(5):
        u = mpc(X)
        assert np.all(np.abs(u) <= 5.0 + 1e-9)
        for plan in mpc.plans:
            if plan is not None:
                assert np.all(np.abs(plan[mpc.iu]) <= 5.0 + 1e-6)
        X = ctx.model.step(X, u, DT)


def test_the_soft_arm_limit_holds_the_arm_back(ctx):
    # Upright with the arm flung at 3 rad/s: balancing carries it ~0.5 rad out. With a soft
    # limit at 0.3 rad the plans trade balance against the excess, and the arm goes less far
    # (the penalty cannot stop it at 0.3 within 5 V while it balances; 0.42 rad measured);
    # without the penalty (arm_penalty = 0) it goes as far as the unconstrained law takes it.
    reach = {}
    for penalty in (10.0, 0.0):
        mpc = MPCController(ctx, arm_limit=0.3, arm_penalty=penalty)
        mpc.reset(1)
        x = np.array([[0.0, np.pi, 3.0, 0.0]])
        theta = []
        for _ in range(500):
            x = ctx.model.step(x, mpc(x), DT)
            theta.append(abs(x[0, 0]))
        reach[penalty] = max(theta)
        assert abs(x[0, 1] - np.pi) < 0.01 and abs(x[0, 0]) < 0.05  # balanced, arm back home
        assert mpc.fallbacks == 0
    assert reach[10.0] < reach[0.0] - 0.05, reach
    assert reach[0.0] > 0.45  # the test's start does carry the arm past the limit


def test_swings_up_from_hanging_and_holds(model):
    # The swing-up task's first start through the loop (the path of `ctrlbox eval`), 4 s of
    # its 6. Measured: 3.51 (upright 0.52 s after the start; 5.51 over the full 6 s, where
    # energy+lqr reaches 5.171; the full episodes are the slow CLI test below).
    ctx = ControlContext(model=model, dt=DT, task="swingup")
    mpc = make_controller("mpc", ctx)
    result = run_task(mpc, model, "swingup", 1, steps=1000)
    for ep in result.episodes:
        assert not ep.terminated
        assert ep.episode_return > 3.4
        last = ep.states[-250:]  # the last second
        assert np.all(np.abs(np.mod(last[:, 1], 2 * np.pi) - np.pi) < 0.02)
        assert np.all(np.abs(last[:, 0]) < 0.1)
        assert np.all(np.abs(ep.actions) <= 5.0 + 1e-9)
    stats = mpc.stats()
    assert stats["mpc_fallbacks"] == 0
    assert stats["mpc_solves"] == 1000


def test_stabilizes_as_the_handover_stabilizer(model):
    # `--handover mpc`: energy pumping hands over to the MPC 20° from upright, which starts
    # there cold (no plan) and holds.
    ctx = ControlContext(model=model, dt=DT, task="swingup")
    sup = HandoverSupervisor(make_controller("energy", ctx), make_controller("mpc", ctx))
    result = run_task(sup, model, "swingup", 1, steps=1000)
    ep = result.episodes[0]
    assert not ep.terminated
    assert [s[2] for s in ep.switches] == ["mpc"]  # caught once, held
    assert ep.episode_return > 3.1  # measured 3.175 (5.175 over 6 s; energy+lqr: 5.171)
    assert np.abs(np.mod(ep.states[-1, 1], 2 * np.pi) - np.pi) < 0.02
    # At the capture the MPC drops the plan it kept while the swing-up drove (it swung through
    # another upright) and falls back to the LQR for the first ticks of the new one: 4 here.
    assert sup.stabilizer.stats()["mpc_fallbacks"] <= 10


def test_a_failed_solve_falls_back_and_is_counted(ctx):
    lqr = make_controller("lqr", ctx)
    # One HPIPM iteration is short of a feasible QP step: the command is the LQR's near
    # upright, 0 V far from it, and each is counted, with no exception.
    mpc = MPCController(ctx, qp_iter=1, warmup_iter=0)
    near = UPRIGHT + np.array([0.05, 0.1, 0.0, 0.0])
    far = np.array([0.0, 1.0, 0.0, 2.0])
    assert mpc(near)[0] == pytest.approx(lqr(near)[0])
    assert mpc(far)[0] == 0.0
    assert mpc.stats()["mpc_fallbacks"] == 2
    # A NaN estimate (a lost sensor): 0 V, counted; then a good estimate is solved again.
    full = MPCController(ctx)
    assert full(np.full(4, np.nan))[0] == 0.0
    assert full.stats()["mpc_fallbacks"] == 1
    assert full(near)[0] == pytest.approx(lqr(near)[0], abs=1.0)
    assert full.stats()["mpc_fallbacks"] == 1
    # ipopt stopped after one iteration from a cold start: not converged, counted.
    short = MPCController(ctx, solver="ipopt", max_iter=1)
    u = short(near)[0]
    s = short.stats()
    assert s["mpc_fallbacks"] + s["mpc_unconverged"] == 1
    assert np.isfinite(u) and abs(u) <= 5.0


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("horizon=0", "option 'horizon' of controller 'mpc' must be in [1, 1000], got 0"),
        ("dt=nan", "option 'dt' of controller 'mpc' must be a finite number, got nan"),
        ("nope=1", "unknown option 'nope' for controller 'mpc'; valid options: horizon, dt"),
        ("solver=cvx", "option 'solver' of controller 'mpc' must be one of rti, ipopt"),
    ],
)
def test_bad_options_are_refused_in_one_line(ctx, option, message):
    key, value = option.split("=")
    with pytest.raises(ControllerError) as exc:
        make_controller("mpc", ctx, **{key: value})
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_option_on_the_command_line_is_one_error_line():
    done = ctrlbox("eval", "-c", "mpc", "--task", "stabilize", "--episodes", "1", "-o", "dt=nan")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert lines == ["error: option 'dt' of controller 'mpc' must be a finite number, got nan"]
    assert "Traceback" not in done.stderr


@pytest.mark.slow
def test_cli_eval_swingup_three_episodes():
    done = ctrlbox("eval", "-c", "mpc", "--task", "swingup", "--episodes", "3", "--json")
    assert done.returncode == 0, done.stderr
    import json

    summary = json.loads(done.stdout.strip().splitlines()[-1])
    assert summary["terminated"] == [False] * 3
    assert min(summary["returns"]) > 5.4


def test_the_run_summary_shows_the_solver_counts_and_times():
    """`ctrlbox run -c mpc`: its solves, unconverged solves, fallbacks and solve times are in
    the summary table and the JSON (``controller_stats``), as the controller counted them; a
    solver starved of iterations (qp_iter=1) falls back on every tick and the summary says so."""
    import json

    args = ("run", "-c", "mpc", "--task", "stabilize", "--duration", "0.2", "--json")
    p = ctrlbox(*args)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    stats = s["controller_stats"]
    assert stats["mpc_solves"] == s["steps"][0] == 50 and stats["mpc_fallbacks"] == 0
    solve = stats["mpc_solve_us"]
    assert 0 < solve["p50"] <= solve["p99"] <= solve["max"]
    table = p.stdout + p.stderr  # the table goes to stderr when --json takes stdout
    assert "mpc fallbacks" in table and "mpc solve p50 / p99 / max" in table
    starved = ctrlbox(*args, "-o", "qp_iter=1", "-o", "warmup_iter=0")
    assert starved.returncode == 0, starved.stderr
    counts = json.loads(starved.stdout.strip().splitlines()[-1])["controller_stats"]
    assert counts["mpc_fallbacks"] == 50
