"""The stability gate by strongly connected components (aci/stability_gate.py) against the dense
computation it replaced: the (N n)x(N n) Jacobian with a dense (N, m, N, n, M) policy Jacobian,
one backward per input component, and the eigenvalues of the whole matrix.

Known answer: the linearised loop is block lower-triangular in the SCCs of "agent i reads agent
j" in topological order, so its eigenvalues are those of the SCC blocks: the largest real parts
agree to rounding (1e-12), the Jacobians to rounding, and the line search's targets exactly
(its decisions are comparisons against a bound that no value here is within 1e-9 of).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_stability_gate import _benchmark

from aci.config import from_dict
from aci.experiment import build
from aci.random_graphs import random_graph


def dense_policy_jacobian(loop) -> torch.Tensor:
    """(N, m, N, n, M): the gate's policy Jacobian as it was computed before the SCCs."""
    N, n, m, M = loop.n_agents, loop.n_states, loop.n_inputs, loop.n_basis
    unit = torch.eye(M, dtype=torch.float64)[:, None, :].expand(M, N, M) * loop.critic.mask
    with torch.enable_grad():
        x = torch.zeros(M, N, n, dtype=torch.float64, requires_grad=True)
        u = loop.policy_terms(loop.ops.upsilon(x), x, unit)[-1]
        rows = [torch.autograd.grad(u[:, i, a].sum(), x, retain_graph=True)[0] for i in range(N) for a in range(m)]
    return torch.stack(rows).reshape(N, m, M, N, n).permute(0, 1, 3, 4, 2)


def dense_jacobian(loop, P, weights, drift) -> torch.Tensor:
    B, N, M = weights.shape
    n = drift.shape[-1]
    du = torch.einsum("iajck,bik->biajc", P, weights)
    g0 = loop.dynamics.input_gain(torch.zeros(1, N, n, dtype=drift.dtype))[0]
    J = torch.einsum("ida,biajc->bidjc", g0, du) + torch.einsum("ij,bicd->bicjd", torch.eye(N, dtype=drift.dtype),
                                                                 drift)
    return J.reshape(B, N * n, N * n)


def dense_max_real_part(loop, P, weights, drift) -> torch.Tensor:
    J = dense_jacobian(loop, P, weights, drift)
    finite = torch.isfinite(J).all(-1).all(-1)
    safe = torch.where(finite[:, None, None], J, -torch.eye(J.shape[-1], dtype=J.dtype))
    re = torch.linalg.eigvals(safe).real.amax(-1)
    return torch.where(finite, re, torch.full_like(re, float("nan")))


def dense_gate(gate, loop, P, parts, critic_weights) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The line search of the dense gate; also every value it compared against the bound."""
    Wa = parts["actor_weights"]
    B, N, M = Wa.shape
    drift = gate.drift_jacobian(loop, parts)
    steps = 2.0 ** -torch.arange(gate.halvings + 1, dtype=Wa.dtype)
    S = steps.shape[0]
    bound = dense_max_real_part(loop, P, Wa, drift).clamp_min(-gate.margin)
    full = dense_max_real_part(loop, P, critic_weights, drift) <= bound
    target, compared = Wa.clone(), [bound]
    drift_s = drift[:, None].expand(B, S, *drift.shape[1:]).reshape(B * S, *drift.shape[1:])
    for i in range(N):
        candidates = target[:, None].repeat(1, S, 1, 1)
        step = critic_weights[:, i] - Wa[:, i]
        candidates[:, :, i] = Wa[:, None, i] + steps[None, :, None] * step[:, None]
        re = dense_max_real_part(loop, P, candidates.reshape(B * S, N, M), drift_s).reshape(B, S)
        compared.append(re - bound[:, None])
        ok = re <= bound[:, None]
        first = ok.to(Wa.dtype).argmax(1)
        s = torch.where(ok.any(1), steps[first], torch.zeros_like(steps[first]))
        target[:, i] = Wa[:, i] + s[:, None] * step
    return torch.where(full[:, None, None], critic_weights, target), compared


def graph_case(n_agents: int, seed: int, support: str):
    A, pin = random_graph(n_agents, seed=seed, pinned=2, max_in_degree=3, cycles=True)
    g = {"graph": seed, "n_agents": n_agents, "adjacency": A, "pinning": pin}
    d = _benchmark().config_dict(g, "extrapolation", starts=4, duration=0.1, step=0.01, record_every=0.1)
    d["solver"]["compile"] = False
    d["agent_defaults"]["basis"]["support"] = support
    ex = build(from_dict(d))
    return ex.loop, ex.loop.layout.unpack(ex.initial_state)


@pytest.mark.parametrize("n_agents, seed, support", [(10, 3, "neighbourhood"), (10, 5, "extended"),
                                                     (30, 1, "neighbourhood")])
def test_scc_gate_is_the_dense_gate(n_agents, seed, support):
    loop, parts = graph_case(n_agents, seed, support)
    gate = loop.gate
    st = gate.structure(loop)
    P = dense_policy_jacobian(loop)
    # the graph has cycles: some SCC has more than one agent, and there is more than one SCC
    sizes = [mem.shape[1] for mem, _ in st["blocks"]]
    assert max(sizes) > 1 and st["n_scc"] > 1
    # the sparse policy Jacobian is the dense one's entries on D_i, and zero elsewhere
    N = loop.n_agents
    scattered = torch.zeros_like(P)
    for i in range(N):
        k = int((st["dep"][i] < N).sum())
        scattered[i, :, st["dep"][i, :k]] = st["policy"][i, :, :k]
    torch.testing.assert_close(scattered, P, rtol=0, atol=0)
    drift = gate.drift_jacobian(loop, parts)
    rng = np.random.default_rng(seed)
    Wa = parts["actor_weights"]
    # about a third of the agents' critics negated (unstable on their own), the rest perturbed
    flip = torch.as_tensor(rng.uniform(size=Wa.shape[:2] + (1,)) < 0.3)
    noise = Wa.abs().mean() * torch.as_tensor(rng.normal(size=Wa.shape))
    critic = (torch.where(flip, -Wa, Wa) + noise) * loop.critic.mask
    for weights in (Wa, critic, -Wa):
        J = dense_jacobian(loop, P, weights, drift)
        torch.testing.assert_close(gate.jacobian(loop, weights, drift), J, rtol=0, atol=1e-14 * float(J.abs().max()))
        dense = dense_max_real_part(loop, P, weights, drift)
        np.testing.assert_allclose(gate.max_real_part(loop, weights, drift).numpy(), dense.numpy(), rtol=0,
                                   atol=1e-12 * max(1.0, float(dense.abs().max())))
    expected, compared = dense_gate(gate, loop, P, parts, critic)
    gated = gate(loop, parts, critic)
    # a tie within rounding could flip a decision; none here, so the targets are bitwise equal
    assert min(float(c.abs().min()) for c in compared) > 1e-9
    torch.testing.assert_close(gated, expected, rtol=0, atol=0)
    assert not torch.equal(gated, critic) and not torch.equal(gated, Wa)  # the search cut some, not all


def test_a_nan_weight_makes_the_largest_real_part_nan():
    loop, parts = graph_case(10, 3, "neighbourhood")
    gate = loop.gate
    drift = gate.drift_jacobian(loop, parts)
    weights = parts["actor_weights"].clone()
    weights[0, 4, 0] = float("nan")
    re = gate.max_real_part(loop, weights, drift)
    assert torch.isnan(re[0]) and torch.isfinite(re[1:]).all()
