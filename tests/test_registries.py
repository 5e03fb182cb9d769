"""The plug-in registries of docs/architecture.md#how-to-add: a solver method (aci.solver.METHODS) and a
critic gain law (aci.critic.GAIN_LAWS) registered by one entry are picked up by the integrator, the
critic and the config's checks; an unknown name gets the error that lists the registered ones."""

import pytest
import torch
from conftest import ROOT

from aci import critic as critic_module
from aci import solver as solver_module
from aci.config import load_config
from aci.experiment import build
from aci.gain_laws import GainLaw
from aci.solver import Integrator, method_class
from aci.solvers import Method
from aci.values import ConfigError

FIVE = ROOT / "configs" / "five_agents.yaml"
AUTHORS = ROOT / "configs" / "single_agent_authors.yaml"


class ToyEuler(Method):
    """Explicit Euler, written here: ``y <- y + h f(k h, y)``."""

    order, stability_interval = 1, 2.0

    def __init__(self, loop, *, compile=False):
        self.loop = loop

    def march(self, state, k0, n_steps, h, cache, multistep):
        for k in range(k0, k0 + n_steps):
            t = torch.full((), k * h, dtype=state.dtype)
            state = state + h * self.loop(t, state)
        return state, None


@pytest.fixture
def toy_method(monkeypatch):
    monkeypatch.setitem(solver_module.METHODS, "toy_euler", ToyEuler)
    return "toy_euler"


def test_a_registered_toy_method_integrates_like_torchdiffeqs_euler(toy_method):
    """Five Euler steps of the five-agent loop through the registry: torchdiffeq's ``euler`` to
    rounding (its step is a difference of grid times, ``(k+1) h - k h``, which differs from ``h``
    in the last bits: 1e-12 relative is ~4,000 ulp of room, far below a wrong stage's O(h))."""
    ex = build(load_config(FIVE, ["solver.compile=false"]))
    with torch.no_grad():
        toy = Integrator(ex.loop, method=toy_method, step_size=1e-4)(ex.initial_state, 0.0, 5e-4)
        ref = Integrator(ex.loop, method="euler", step_size=1e-4)(ex.initial_state, 0.0, 5e-4)
    assert method_class(toy_method) is ToyEuler
    rel = ((toy - ref).abs() / (ref.abs() + 1.0)).max().item()
    assert rel < 1e-12, rel
    assert not torch.equal(toy, ex.initial_state)


def test_a_registered_toy_method_passes_the_configs_check_and_runs(toy_method):
    """``solver.method: toy_euler`` loads, builds and simulates (0.002 s, events included)."""
    cfg = load_config(FIVE, [f"solver.method={toy_method}", "solver.step_size=1e-4",
                             "solver.startup_duration=0", "solver.record_every=1e-3",
                             "solver.chunk=1e-3", "solver.duration=2e-3", "solver.compile=false"])
    result = build(cfg).simulate()
    assert result.states.shape[0] == 3 and not result.any_diverged


def test_an_unknown_method_is_refused_with_the_registered_ones(toy_method):
    with pytest.raises(ConfigError) as err:
        load_config(FIVE, ["solver.method=nope"])
    assert "solver.method: unknown 'nope'; valid: split_rk4, rk4_fused, rk4, euler, midpoint, heun2, " \
           "heun3, toy_euler" in str(err.value)
    ex = build(load_config(FIVE, ["solver.compile=false"]))
    with pytest.raises(ValueError, match="unknown method 'nope'; valid: split_rk4, .*toy_euler"):
        Integrator(ex.loop, method="nope")


class ToyGrowth(GainLaw):
    """``gamma' = beta gamma``: no collapse term at all (a = b = 0, p = 1, unbounded)."""

    @staticmethod
    def coefficients(critic):
        zero = torch.zeros_like(critic.eta_c)
        return zero, zero, critic.beta

    @classmethod
    def check(cls, name, critic_cfg, where):
        if critic_cfg.beta <= 0:
            raise ConfigError(f"{where}.critic.beta: the {name} law needs beta > 0, got "
                                    f"{critic_cfg.beta:g}")


@pytest.fixture
def toy_law(monkeypatch):
    monkeypatch.setitem(critic_module.GAIN_LAWS, "toy_growth", ToyGrowth)
    return "toy_growth"


def _terms(N, M, B=2, P=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen, dtype=torch.float64)  # noqa: E731
    A = r(B, N, M, M)
    gain = A @ A.transpose(-1, -2) + 50 * torch.eye(M, dtype=torch.float64)
    return r(B, N, M), gain, r(B, N, M), r(B, N), r(B, P, N, M), r(B, P, N)


def test_a_registered_toy_gain_law_sets_its_agents_rate_and_leaves_the_others(toy_law):
    """Agents 1 and 3 follow the toy law, 2, 4 and 5 the seed's: the toy agents' gamma' is
    beta gamma exactly; the seed agents' equals that of a critic where every agent follows the
    seed, bit for bit (each agent's coefficients come from its own law alone)."""
    ex = build(load_config(FIVE, ["solver.compile=false"]))
    basis = ex.loop.critic.basis
    gains = dict(eta_c=0.7, eta_c2=0.5, nu=0.005, forgetting=0.1, beta=3.0, initial_gain=100.0)
    laws = [toy_law, "seed", toy_law, "seed", "seed"]
    mixed = critic_module.Critic(basis, gain_law=laws, **gains)
    seed = critic_module.Critic(basis, gain_law="seed", **gains)
    W, gain, omega, delta, pw, pd = _terms(5, basis.n_basis)
    w_mixed, g_mixed, _, _ = mixed.extrapolated_derivatives(W, gain, omega, delta, pw, pd)
    w_seed, g_seed, _, _ = seed.extrapolated_derivatives(W, gain, omega, delta, pw, pd)
    assert torch.equal(w_mixed, w_seed)  # Wc' is the same under every law
    toy, own = torch.tensor([0, 2]), torch.tensor([1, 3, 4])
    assert torch.equal(g_mixed[:, toy], 3.0 * gain[:, toy])
    assert torch.equal(g_mixed[:, own], g_seed[:, own])
    assert not torch.equal(g_seed[:, toy], g_mixed[:, toy])


def test_a_registered_toy_gain_law_is_checked_by_its_own_check(toy_law):
    """The config names the toy law; the load runs the law's own check, with the key path."""
    cfg = load_config(AUTHORS, [f"agents.1.critic.gain_law={toy_law}", "agents.1.critic.beta=1"])
    assert cfg.agents[0].critic.gain_law == toy_law
    with pytest.raises(ConfigError, match=r"agents\.1\.critic\.beta: the toy_growth law needs beta > 0, got 0"):
        load_config(AUTHORS, [f"agents.1.critic.gain_law={toy_law}", "agents.1.critic.beta=0"])


def test_an_unknown_gain_law_is_refused_with_the_registered_ones(toy_law):
    with pytest.raises(ConfigError) as err:
        load_config(AUTHORS, ["agents.1.critic.gain_law=nope"])
    assert "agents.1.critic.gain_law: must be one of seed, scaled_forgetting, authors_2016, authors_2018, " \
           "toy_growth, got 'nope'" in str(err.value)
