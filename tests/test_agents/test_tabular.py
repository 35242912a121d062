"""Exact checks of the tabular dual RL solvers against their primals and the paper's claims."""
import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from agents.divergences import DIVERGENCES
from agents.tabular import dual, primal
from agents.tabular.experiments import (ExperimentConfig, estimate_visitations, gridworld_instance,
                                        two_step_instance, visitation_errors)
from agents.tabular.extraction import recoil_extraction_weights, weighted_bc_policy
from agents.tabular.figures import bounded_gaussian, main
from agents.tabular.implicit import implicit_maximizer, implicit_maximizer_limit
from agents.tabular.mdp import (TabularMDP, flow_constraints_q, flow_constraints_v, policy_from_visitation,
                                random_mdp, random_policy, total_variation, visitation)

# Every f of Table 2 whose conjugate is differentiable, i.e. for which Eq. 9 defines the ratio.
SMOOTH = [name for name, d in DIVERGENCES.items() if not d.star_closed]
GAP = 1e-6


@pytest.fixture(scope="module")
def setting():
    rng = np.random.default_rng(1)
    n_states, n_actions = 6, 3
    mdp = random_mdp(rng, n_states, n_actions, 0.9)
    return dict(
        mdp=mdp, rng=rng,
        replay=visitation(mdp, random_policy(rng, n_states, n_actions)),
        expert_policy=random_policy(rng, n_states, n_actions),
        policy=random_policy(rng, n_states, n_actions),
        reward=rng.normal(size=(n_states, n_actions)),
        # the same expert started elsewhere: a d^E that no policy achieves from d_0
        other_start=TabularMDP(mdp.transitions, rng.dirichlet(np.ones(n_states)), 0.9),
    )


def test_visitation_is_the_discounted_occupancy(setting):
    mdp, pi = setting["mdp"], setting["policy"]
    d = visitation(mdp, pi)
    # Eq. 2 summed directly: (1 - gamma) sum_t gamma^t P(s_t = s, a_t = a).
    p_pi = np.einsum("sap,pb->sapb", mdp.transitions, pi).reshape(d.size, d.size)
    step = (mdp.initial[:, None] * pi).reshape(-1)
    series = np.zeros_like(step)
    for t in range(600):
        series += (1 - mdp.discount) * mdp.discount ** t * step
        step = step @ p_pi
    np.testing.assert_allclose(d.reshape(-1), series, atol=1e-12)
    for lhs, rhs in (flow_constraints_v(mdp), flow_constraints_q(mdp, pi)):
        np.testing.assert_allclose(lhs @ d.reshape(-1), rhs, atol=1e-14)
    np.testing.assert_allclose(policy_from_visitation(d), pi, atol=1e-12)


@pytest.mark.parametrize("name", SMOOTH)
@pytest.mark.parametrize("alpha", [1.0, 0.3])
def test_dual_v_matches_v_cop(setting, name, alpha):
    """Strong duality for Eq. 6 / Eq. 8 (A.2 form), and Eq. 9's ratio recovers the primal optimum."""
    mdp, reference, reward = setting["mdp"], setting["replay"], setting["reward"]
    p = primal.v_cop(mdp, reference, reward, name, alpha)
    s = dual.solve_dual(dual.dual_v(mdp, reference, reward, name, alpha))
    assert abs(p.value - s.value) < GAP
    np.testing.assert_allclose(s.visitation, p.visitation, atol=1e-6)
    np.testing.assert_allclose(s.ratio * reference, s.visitation, atol=1e-14)


@pytest.mark.parametrize("positivity", [True, False])
def test_chi2_positivity_constraint(setting, positivity):
    """chi^2 is defined for t < 0: without A.2's f_p*, the dual's optimum is a signed "visitation"."""
    mdp, reference = setting["mdp"], setting["replay"]
    reward = 3.0 * setting["reward"]
    p = primal.v_cop(mdp, reference, reward, "chi2", 0.3, positivity)
    s = dual.solve_dual(dual.dual_v(mdp, reference, reward, "chi2", 0.3, positivity))
    assert abs(p.value - s.value) < GAP
    np.testing.assert_allclose(s.visitation, p.visitation, atol=1e-6)
    if positivity:
        assert s.visitation.min() >= 0 and np.sum(s.visitation == 0) > 0  # the constraint binds
    else:
        assert s.visitation.min() < -1e-2


@pytest.mark.parametrize("name", SMOOTH)
def test_dual_q_matches_q_cop_and_recovers_d_pi(setting, name):
    """Eq. 5 / Eq. 7 for a fixed pi: the only feasible d is d^pi, and Eq. 9 returns it."""
    mdp, pi, reference, reward = setting["mdp"], setting["policy"], setting["replay"], setting["reward"]
    p = primal.q_cop(mdp, pi, reference, reward, name, 0.5)
    s = dual.solve_dual(dual.dual_q(mdp, pi, reference, reward, name, 0.5))
    assert abs(p.value - s.value) < GAP
    np.testing.assert_allclose(s.visitation, visitation(mdp, pi), atol=1e-8)
    np.testing.assert_allclose(p.visitation, visitation(mdp, pi), atol=1e-6)


def test_dual_q_outer_max_is_v_cop(setting):
    """max_pi min_Q of Eq. 7 equals V-CoP (Eq. 6), attained at pi* = d*/d*(s)."""
    mdp, reference, reward, rng = setting["mdp"], setting["replay"], setting["reward"], setting["rng"]
    v = primal.v_cop(mdp, reference, reward, "reverse_kl", 0.5)
    best = dual.solve_dual(dual.dual_q(mdp, policy_from_visitation(v.visitation), reference, reward,
                                       "reverse_kl", 0.5))
    assert abs(best.value - v.value) < GAP
    for _ in range(3):
        other = random_policy(rng, mdp.n_states, mdp.n_actions)
        assert dual.solve_dual(dual.dual_q(mdp, other, reference, reward, "reverse_kl", 0.5)).value < v.value


@pytest.mark.parametrize("name", SMOOTH)
@pytest.mark.parametrize("achievable", [True, False])
def test_recoil_matches_its_primal(setting, name, achievable):
    """Lemma 3/4: Eq. 14/15 are the duals of Eq. 13 (and its V form); w is the mixture ratio."""
    mdp, replay, pi, beta = setting["mdp"], setting["replay"], setting["policy"], 0.5
    expert = visitation(mdp if achievable else setting["other_start"], setting["expert_policy"])
    mixture = beta * expert + (1 - beta) * replay
    p = primal.recoil_cop(mdp, expert, replay, beta, name)
    s = dual.solve_dual(dual.recoil_v(mdp, expert, replay, beta, name))
    assert abs(p.value - s.value) < GAP
    np.testing.assert_allclose(s.visitation, p.visitation, atol=1e-6)
    np.testing.assert_allclose(s.ratio, (beta * p.visitation + (1 - beta) * replay) / mixture, atol=1e-5)
    if achievable:  # D_f = 0 at d = d^E: the global optimum of the imitation objective
        np.testing.assert_allclose(s.visitation, expert, atol=1e-6)
        assert abs(s.value) < GAP
    else:
        assert np.abs(s.ratio - 1).max() > 1e-2
    pq = primal.recoil_cop(mdp, expert, replay, beta, name, policy=pi)
    sq = dual.solve_dual(dual.recoil_q(mdp, pi, expert, replay, beta, name))
    assert abs(pq.value - sq.value) < GAP
    np.testing.assert_allclose(sq.visitation, visitation(mdp, pi), atol=1e-8)


def test_recoil_positivity_only_keeps_the_mixture_nonnegative(setting):
    """f_p* in Eq. 15 dualises beta d + (1-beta) d^R >= 0, not d >= 0 (which needs Eq. 117's p clamp):
    with an expert visitation no policy achieves, ReCOIL-V's optimum can be a signed measure."""
    mdp, replay, beta = setting["mdp"], setting["replay"], 0.5
    deterministic = np.eye(mdp.n_actions)[np.arange(mdp.n_states) % mdp.n_actions]
    expert = visitation(setting["other_start"], deterministic)
    p = primal.recoil_cop(mdp, expert, replay, beta, "chi2")
    s = dual.solve_dual(dual.recoil_v(mdp, expert, replay, beta, "chi2"))
    assert abs(p.value - s.value) < GAP
    assert s.visitation.min() < -1e-3
    assert np.all(beta * s.visitation + (1 - beta) * replay >= -1e-12)


def test_smodice_matches_its_primal_and_eq104(setting):
    """Eq. 105-108 under coverage (full-support expert): duality, and value = -KL(d || d^E) (Eq. 104)."""
    mdp, replay, pi = setting["mdp"], setting["replay"], setting["policy"]
    expert = visitation(mdp, setting["expert_policy"])
    p = primal.smodice_cop(mdp, expert, replay)
    s = dual.solve_dual(dual.smodice_v(mdp, expert, replay))
    assert abs(p.value - s.value) < GAP
    np.testing.assert_allclose(s.visitation, expert, atol=1e-6)  # -KL(d || d^E) is maximised by d^E
    sq = dual.solve_dual(dual.smodice_q(mdp, pi, expert, replay))
    d_pi = visitation(mdp, pi)
    assert abs(sq.value + np.sum(d_pi * np.log(d_pi / expert))) < GAP
    np.testing.assert_allclose(sq.ratio, d_pi / replay, rtol=1e-7)


def test_iq_learn_needs_expert_coverage(setting):
    """IQ-Learn (Eq. 10) is exact when d^E covers d^pi and unbounded when it does not."""
    mdp, pi = setting["mdp"], setting["policy"]
    covering = visitation(mdp, setting["expert_policy"])
    s = dual.solve_dual(dual.iq_learn(mdp, pi, covering))
    np.testing.assert_allclose(s.visitation, visitation(mdp, pi), atol=1e-8)
    np.testing.assert_allclose(s.ratio, visitation(mdp, pi) / covering, rtol=1e-6)
    deterministic = np.eye(mdp.n_actions)[np.zeros(mdp.n_states, int)]
    with pytest.raises(dual.UnboundedDualError):
        dual.solve_dual(dual.iq_learn(mdp, pi, visitation(mdp, deterministic)))


def test_total_variation_is_refused(setting):
    with pytest.raises(ValueError, match="ratio of Eq. 9 is undefined"):
        dual.dual_v(setting["mdp"], setting["replay"], None, "tv")


# -- Figure 5 and 6 --------------------------------------------------------------------------------

FAST = ExperimentConfig(n_instances=20)


def test_figure5_recoil_recovers_the_agent_visitation():
    errors = visitation_errors(two_step_instance, FAST)
    assert errors["ReCOIL"].max() < 1e-3
    assert errors["IQ-Learn"].min() > 0.3 and errors["SMODICE"].min() > 0.3


def test_figure5_smodice_fails_only_through_its_reward_support():
    """With a full-support expert the r^imit of Eq. 105 is finite and SMODICE's ratio is exact."""
    inst = two_step_instance(np.random.default_rng(0), FAST)
    smoothed = 0.9 * inst.expert + 0.1 * inst.replay
    inst = dataclasses.replace(inst, expert=smoothed)
    assert total_variation(estimate_visitations(inst, FAST)["SMODICE"], inst.agent) < 1e-6


def test_figure6_recoil_beats_both_baselines_without_coverage():
    errors = visitation_errors(gridworld_instance, FAST)
    assert errors["ReCOIL"].mean() < errors["IQ-Learn"].mean() < errors["SMODICE"].mean()
    assert np.all(errors["ReCOIL"] < errors["IQ-Learn"]) and np.all(errors["ReCOIL"] < errors["SMODICE"])
    inst = gridworld_instance(np.random.default_rng(0), FAST)  # coverage does fail there
    with pytest.raises(dual.UnboundedDualError):
        dual.solve_dual(dual.recoil_q(inst.mdp, inst.policy, inst.expert, inst.replay, FAST.beta))


# -- Lemma 7 ---------------------------------------------------------------------------------------

LAMBDAS = [0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999, 1 - 1e-4, 1 - 1e-6]


@pytest.fixture(scope="module")
def samples():
    return bounded_gaussian(np.random.default_rng(0))


@pytest.mark.parametrize("name", list(DIVERGENCES))
def test_lemma7_monotone_and_limit(samples, name):
    values = np.array([implicit_maximizer(samples, name, lam) for lam in LAMBDAS])
    assert np.all(np.diff(values) >= -1e-10)  # v_{lambda_1} <= v_{lambda_2} (Eq. 63)
    top = samples.max()
    limit = implicit_maximizer_limit(samples, name)
    if np.isfinite(limit):  # chi^2 -> x* + 2, TV -> x* + 1/2
        assert limit - 0.05 < values[-1] <= limit + 1e-9
        assert abs(values[-1] + DIVERGENCES[name].f_prime_at_zero - top) < 0.05  # shifted generator
    else:  # f'(0+) = -inf: v_lambda leaves the support and grows without bound
        assert values[-1] > top + 5 and values[-1] - values[-3] > 2


def test_lemma7_reverse_kl_closed_form(samples):
    lam = 0.9
    expected = np.log(np.mean(np.exp(samples - 1))) + np.log(lam / (1 - lam))
    assert implicit_maximizer(samples, "reverse_kl", lam) == pytest.approx(expected, abs=1e-10)


# -- policy extraction -----------------------------------------------------------------------------

@pytest.mark.parametrize("achievable", [True, False])
@pytest.mark.parametrize("name", ["chi2", "reverse_kl"])
def test_recoil_extraction_recovers_the_optimal_policy(setting, achievable, name):
    mdp, replay, beta = setting["mdp"], setting["replay"], 0.3
    expert = visitation(mdp if achievable else setting["other_start"], setting["expert_policy"])
    s = dual.solve_dual(dual.recoil_v(mdp, expert, replay, beta, name))
    optimum = primal.recoil_cop(mdp, expert, replay, beta, name).visitation
    assert optimum.min() > 0  # a valid visitation, so pi* = d*/d*(s) is a policy
    pi_star = policy_from_visitation(optimum)
    mixture = beta * expert + (1 - beta) * replay
    weights = recoil_extraction_weights(s.ratio, expert, replay, beta)
    np.testing.assert_allclose(weighted_bc_policy(weights, mixture), pi_star, atol=1e-6)
    if achievable:
        np.testing.assert_allclose(pi_star, setting["expert_policy"], atol=1e-6)
    # Weighting by w alone fits beta d* + (1 - beta) d^R, not d*.
    assert np.abs(weighted_bc_policy(s.ratio, mixture) - pi_star).max() > 0.05
    # The per-sample form: weight w on expert samples, w - 1 on offline samples (scaled (1-beta)/beta).
    per_sample = expert * s.ratio + (1 - beta) / beta * replay * (s.ratio - 1)
    np.testing.assert_allclose(per_sample, mixture * weights, atol=1e-14)


# -- packaging -------------------------------------------------------------------------------------

def test_tabular_code_does_not_import_torch():
    """agents.tabular and agents.divergences never import torch (the package root may)."""
    root = Path(__file__).resolve().parents[2] / "agents"
    for path in [root / "divergences.py", *sorted((root / "tabular").glob("*.py"))]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] == "torch" for n in names), path


def test_figure_command_writes_all_outputs(tmp_path):
    main(["--out", str(tmp_path), "--instances", "2"])
    names = {p.name for p in tmp_path.iterdir()}
    assert {"fig2_implicit_maximizers.png", "fig5_two_step_mdp.png", "fig6_gridworld.png",
            "errors.md"} <= names
    table = (tmp_path / "errors.md").read_text()
    assert "| Figure 5: 2-timestep MDP" in table and "| Pearson chi^2 |" in table


@pytest.mark.parametrize("achievable", [True, False])
def test_v_zero_minimises_eq15_exactly_when_the_expert_is_reachable(setting, achievable):
    """Why ``recoil-eq15`` is only an ablation: with zero reward Eq. 15 is convex and its gradient
    at V = 0 is beta times the flow residual of d^E, zero when d^E is a visitation from d0. Then
    V = 0 is optimal and the ratio is 1 everywhere (BC on the expert data); otherwise it is not."""
    mdp, replay, beta = setting["mdp"], setting["replay"], 0.5
    expert = visitation(mdp if achievable else setting["other_start"], setting["expert_policy"])
    objective = dual.recoil_v(mdp, expert, replay, beta, "chi2")
    best = dual.solve_dual(objective)
    at_zero = objective.value(np.zeros(mdp.n_states))
    if achievable:
        assert abs(at_zero - best.value) < GAP
        np.testing.assert_allclose(objective.ratio(np.zeros(mdp.n_states)), 1.0)
    else:
        assert at_zero > best.value + 1e-3
