"""The stability gate's large-SCC options (aci/stability_gate.py): one common step for the agents
of an SCC of more than ``gate_joint_above`` agents, and the rightmost eigenvalue by ARPACK above
``gate_sparse_above``.

Known answers: the joint search against the same search done on the dense (N n)x(N n) Jacobian
(test_stability_gate_scc's), step by step with every processed agent's target in place: the
targets are bitwise equal (every compared value is more than 1e-9 from the bound); the targets
keep the dense loop's largest real part at or below the bound. The sparse solver against dense
eigenvalues of the same blocks: within 1e-10 (ARPACK's tolerance 1e-12, relative).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_stability_gate import graph_config
from test_stability_gate_scc import dense_max_real_part, dense_policy_jacobian, graph_case

from aci.config import ConfigError, from_dict
from aci.stability_gate import StabilityGate


def perturbed_critic(loop, parts, seed):
    """About a third of the agents' critics negated (unstable on their own), the rest perturbed."""
    rng = np.random.default_rng(seed)
    Wa = parts["actor_weights"]
    flip = torch.as_tensor(rng.uniform(size=Wa.shape[:2] + (1,)) < 0.3)
    noise = Wa.abs().mean() * torch.as_tensor(rng.normal(size=Wa.shape))
    return (torch.where(flip, -Wa, Wa) + noise) * loop.critic.mask


def dense_joint_gate(gate, loop, P, parts, critic_weights):
    """The gate's search on the dense Jacobian: agents in turn; an SCC of more than
    ``gate.joint_above`` agents takes one step, at its first member; every value compared too."""
    Wa = parts["actor_weights"]
    B, N, M = Wa.shape
    st = gate.structure(loop)
    drift = gate.drift_jacobian(loop, parts)
    steps = 2.0 ** -torch.arange(gate.halvings + 1, dtype=Wa.dtype)
    bound = dense_max_real_part(loop, P, Wa, drift).clamp_min(-gate.margin)
    full = dense_max_real_part(loop, P, critic_weights, drift) <= bound
    target, compared = Wa.clone(), []
    for i in range(N):
        g, c, p = st["where"][i]
        members = st["blocks"][g][0][c]
        joint = len(members) > gate.joint_above
        if joint and p != 0:
            continue
        group = members if joint else torch.tensor([i])
        for b in range(B):
            for s in list(steps) + [0.0]:
                trial = target[b:b + 1].clone()
                trial[0, group] = Wa[b, group] + s * (critic_weights[b, group] - Wa[b, group])
                re = dense_max_real_part(loop, P, trial, drift[b:b + 1])[0]
                if s == 0.0:
                    break
                compared.append(float(re - bound[b]))
                if re <= bound[b]:
                    break
            target[b, group] = trial[0, group]
    return torch.where(full[:, None, None], critic_weights, target), compared, bound


@pytest.fixture(scope="module")
def case():
    loop, parts = graph_case(30, 1, "neighbourhood")
    return loop, parts, dense_policy_jacobian(loop)


def test_the_joint_gate_is_the_dense_joint_search_and_keeps_the_loop_stable(case):
    loop, parts, P = case
    gate = StabilityGate(loop.gate.margin, loop.gate.halvings, joint_above=1)
    sizes = sorted(mem.shape[1] for mem, _ in gate.structure(loop)["blocks"])
    assert sizes[-1] > 1  # some SCC takes the joint step
    critic = perturbed_critic(loop, parts, 1)
    expected, compared, bound = dense_joint_gate(gate, loop, P, parts, critic)
    gated = gate(loop, parts, critic)
    assert min(abs(c) for c in compared) > 1e-9  # no decision within rounding of the bound
    torch.testing.assert_close(gated, expected, rtol=0, atol=0)
    drift = gate.drift_jacobian(loop, parts)
    assert (dense_max_real_part(loop, P, gated, drift) <= bound).all()
    # the joint search is not the per-agent one here (the option changes the targets) ...
    per_agent = StabilityGate(loop.gate.margin, loop.gate.halvings)(loop, parts, critic)
    assert not torch.equal(gated, per_agent)
    # ... and it cut some steps, not all
    assert not torch.equal(gated, critic) and not torch.equal(gated, parts["actor_weights"])


def test_the_default_thresholds_leave_the_small_graph_gate_unchanged(case):
    loop, parts, _ = case
    assert max(mem.shape[1] for mem, _ in loop.gate.structure(loop)["blocks"]) <= 20
    critic = perturbed_critic(loop, parts, 2)
    default = loop.gate(loop, parts, critic)
    never = StabilityGate(loop.gate.margin, loop.gate.halvings, joint_above=10**6, sparse_above=10**6)
    torch.testing.assert_close(default, never(loop, parts, critic), rtol=0, atol=0)


def test_the_sparse_rightmost_eigenvalue_is_the_dense_one(case):
    loop, parts, _ = case
    gate = loop.gate
    st = gate.structure(loop)
    drift = gate.drift_jacobian(loop, parts)
    critic = perturbed_critic(loop, parts, 3)
    mem, slots = max(st["blocks"], key=lambda b: b[0].shape[1])
    for weights in (parts["actor_weights"], critic, -parts["actor_weights"]):
        blocks = gate._gather(gate.rows(loop, weights, drift), mem, slots)  # (B, G, s n, s n)
        dense = gate._largest_real_part(blocks)
        sparse = gate._sparse_largest_real_part(blocks)
        np.testing.assert_allclose(sparse.numpy(), dense.numpy(), rtol=0, atol=1e-10)
    # the whole gate with every SCC of more than one agent through ARPACK: the same targets
    all_sparse = StabilityGate(gate.margin, gate.halvings, sparse_above=1)
    torch.testing.assert_close(all_sparse(loop, parts, critic), gate(loop, parts, critic), rtol=0, atol=0)


def test_sparse_falls_back_to_dense_when_arpack_does_not_converge(case, monkeypatch):
    import scipy.sparse.linalg as sla

    def no_convergence(*args, **kwargs):
        raise sla.ArpackNoConvergence("no convergence", np.zeros(0), np.zeros((0, 0)))

    loop, parts, _ = case
    gate = loop.gate
    st = gate.structure(loop)
    mem, slots = max(st["blocks"], key=lambda b: b[0].shape[1])
    blocks = gate._gather(gate.rows(loop, parts["actor_weights"], gate.drift_jacobian(loop, parts)), mem, slots)
    monkeypatch.setattr(sla, "eigs", no_convergence)
    torch.testing.assert_close(gate._sparse_largest_real_part(blocks), gate._largest_real_part(blocks),
                               rtol=0, atol=0)


@pytest.mark.parametrize("name", ["gate_joint_above", "gate_sparse_above"])
@pytest.mark.parametrize("value", [0, -3, 2.5, True, "many"])
def test_bad_large_scc_thresholds_are_one_config_error(name, value):
    d = graph_config(14, gate=True)
    d["extrapolation"][name] = value
    with pytest.raises(ConfigError, match=f"extrapolation.{name}: ") as err:
        from_dict(d)
    assert repr(value) in str(err.value)


def test_the_sparse_rightmost_eigenvalue_on_a_300_state_cooperative_loop():
    # ARPACK's 40 vectors are fewer than the 300 states here (the 30-agent graph's 40-state block
    # above is a full Krylov space): J = I (x) A - c (L + G) (x) B K, the paper agent's
    # linearisation A = [[-1, 1], [-0.5, 4]], B = [0, 3]', K = [0, 3] at gains c that make the
    # loop stable, marginal and unstable
    from aci.graph import Graph
    from aci.random_graphs import random_graph

    A_graph, pin = random_graph(150, seed=7, pinned=5, max_in_degree=3, cycles=True)
    LG = Graph(A_graph, pin).pinned_laplacian
    A = np.array([[-1.0, 1.0], [-0.5, 4.0]])
    BK = np.array([[0.0, 0.0], [0.0, 9.0]])
    for c in (0.05, 0.5, 5.0):
        J = torch.as_tensor(np.kron(np.eye(150), A) - c * np.kron(LG, BK))[None]
        dense = StabilityGate._largest_real_part(J)
        sparse = StabilityGate._sparse_largest_real_part(J)
        np.testing.assert_allclose(sparse.numpy(), dense.numpy(), rtol=0, atol=1e-10)
