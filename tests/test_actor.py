"""The actor's projection (SPEC section 4): ``Wa' = proj(-eta_a (Wa - Wc))`` keeps ``||Wa|| <= bound``.

The expected rates are written out here from the SPEC's law, not taken from :mod:`aci.actor`:
inside the ball (or pointing inward) the rate is ``-eta_a (Wa - Wc)``; on the sphere, an outward
rate loses its radial part, ``rate - (Wa . rate / ||Wa||^2) Wa``.
"""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT

from aci.config import load_config
from aci.experiment import build
from aci.solver import run_simulation

ETA_A = 5.0  # configs/single_agent.yaml's agent 1
BOUND = 1.0


def bounded_single_agent(*overrides, actor_weights="[0, 1, 0]"):
    cfg = load_config(ROOT / "configs" / "single_agent.yaml",
                      ["identifier.kind=exact", "probe.amplitude=0", f"agents.1.actor.bound={BOUND}",
                       f"agents.1.actor.initial_weights={actor_weights}", *overrides])
    assert cfg.agents[0].actor.eta_a == ETA_A
    return build(cfg)


def actor_rate_at(loop, actor_weights, critic_weights):
    """The loop's ``Wa'`` (B, M) at random states x with the given weights (B, M)."""
    B, M = actor_weights.shape
    parts = {"x": 4 * torch.rand(B, 1, 2) - 2, "critic_weights": critic_weights[:, None],
             "actor_weights": actor_weights[:, None],
             "critic_gain": 5000.0 * torch.eye(M).expand(B, 1, M, M).clone(),
             "cost": torch.zeros(B, 1)}
    ev = loop.evaluate(torch.zeros(B), loop.layout.pack(parts))
    return ev.derivatives["actor_weights"][:, 0]


def test_projection_is_inactive_inside_the_ball():
    loop = bounded_single_agent().loop
    direction = torch.randn(200, 3)
    wa = 0.9 * BOUND * torch.rand(200, 1) * direction / direction.norm(dim=-1, keepdim=True)
    wc = 3 * torch.randn(200, 3)  # many of these rates point outward: they must not be touched
    rate = actor_rate_at(loop, wa, wc)
    assert ((wa * (wc - wa)).sum(-1) > 0).float().mean() > 0.3
    # One product and one difference per entry: the same rounding as the hand formula, bar ulps.
    torch.testing.assert_close(rate, -ETA_A * (wa - wc), rtol=0, atol=1e-13)


def test_projected_rate_is_tangent_or_inward_on_the_boundary():
    loop = bounded_single_agent().loop
    direction = torch.randn(400, 3)
    # A hair outside the sphere, so that rounding cannot put a point inside it.
    wa = (BOUND + 1e-12) * direction / direction.norm(dim=-1, keepdim=True)
    wc = 2 * torch.randn(400, 3)
    free = -ETA_A * (wa - wc)
    outward = (wa * free).sum(-1) > 0
    assert 0.2 < outward.float().mean() < 0.8  # both cases are exercised
    rate = actor_rate_at(loop, wa, wc)
    radial = (wa * rate).sum(-1)
    # Outward rates become tangent: |Wa . rate| is rounding of O(10) products, ~1e-15.
    assert radial[outward].abs().max() < 1e-12
    hand = free - ((wa * free).sum(-1) / (wa * wa).sum(-1))[:, None] * wa
    torch.testing.assert_close(rate[outward], hand[outward], rtol=0, atol=1e-12)
    # Inward rates are left as they are (they point into the ball already).
    assert torch.all(radial[~outward] <= 0)
    torch.testing.assert_close(rate[~outward], free[~outward], rtol=0, atol=1e-13)


def test_actor_weights_stay_in_the_ball_during_a_run():
    """Wa starts on the sphere and the critic (||Wc|| ~ 1.4-1.7 over the run) pulls it outward.

    RK4 on a field tangent to the sphere conserves ||Wa|| to high order; what is left is the first
    step, whose first stage (Wa . rate = 0 at t = 0, so unprojected) is tangent only to first order:
    an overshoot ~ h^2 |Wa'|^2 <= h^2 (eta_a ||Wa - Wc||)^2 ~ 1e-6 * 100 = 1e-4 at h = 1e-3
    (seen: 1.9e-5 at h = 1e-3, 5.0e-6 at h = 5e-4, i.e. O(h^2)). Without the projection, ||Wa||
    follows ||Wc|| to about 1.4 within 0.3 s.
    """
    h = 1e-3
    ex = bounded_single_agent("agents.1.critic.initial_weights=[1, 1, 1]")
    result = run_simulation(ex.loop, ex.initial_state, duration=0.3, method="rk4", step_size=h,
                            record_every=0.01, chunk=1.0)
    parts = ex.loop.layout.unpack(result.states[:, 0])
    norm = parts["actor_weights"][:, 0].norm(dim=-1)  # (T,)
    assert torch.all(torch.isfinite(norm))
    assert norm.max() <= BOUND + h**2 * (ETA_A * 2.0) ** 2, norm.max() - BOUND
    # The projection was active the whole run: the critic stayed outside the ball, and Wa on it.
    assert torch.all(parts["critic_weights"][1:, 0].norm(dim=-1) > 1.2 * BOUND)
    assert norm.min() >= BOUND - 1e-12
    # and Wa turns towards the critic: the angle between them shrinks.
    wa, wc = parts["actor_weights"][:, 0], parts["critic_weights"][:, 0]
    cosine = (wa * wc).sum(-1) / (norm * wc.norm(dim=-1))
    assert cosine[-1] > cosine[0] + 0.1


@pytest.mark.parametrize("weights", ["[0.9, 0.9, 0]", "1.0"])
def test_initial_actor_weights_outside_the_ball_are_rejected(weights):
    from aci.config import ConfigError

    with pytest.raises(ConfigError, match="actor.bound"):
        bounded_single_agent(actor_weights=weights)
