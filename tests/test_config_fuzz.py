"""Property: the loader builds an experiment that runs one step, or raises ConfigError.

Configs are drawn as random but mostly sensible experiments (random graphs, which are often not
reachable from the leader; paper or linear agents of random size; random gains, bases of every
kind and initial weights), then 0-2 random corruptions put a bad value of any type at a known or unknown key.
Whatever comes out, ``from_dict`` + ``build`` + one integrator step must either work or raise
:class:`ConfigError`; anything else is a bug of the loader. The counts of tried, built and
rejected configs are printed (``pytest -s``) and written to ``$ACI_FUZZ_COUNTS`` when set.
"""

from __future__ import annotations

import json
import os
from collections import Counter

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aci.config import ConfigError, from_dict
from aci.experiment import build
from aci.solver import METHODS, run_simulation

COUNTS: Counter = Counter()
MAX_EXAMPLES = 150

SMALL = st.floats(-3.0, 3.0, allow_nan=False)
BAD_VALUES = st.one_of(
    st.sampled_from([None, "x", "1e-3", True, False, [], [1.0], [[1.0]], [[1.0, 2.0]], {},
                     {"k": 1}, {1: 1.0}, -1, 0, 1, 2.5, -0.5, 10**30, float("nan"), float("inf"),
                     -float("inf"), 1e300, -1e-300, ".inf"]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-3, 3),
)
FIELDS = [
    "name", "seed", "dtype", "device", "graph", "graph.adjacency", "graph.pinning", "dynamics",
    "dynamics.kind", "dynamics.A", "dynamics.B", "identifier.kind", "identifier.n_hidden",
    "identifier.k_f", "identifier.alpha_f", "identifier.gamma_f", "identifier.beta_1f",
    "identifier.gamma_wf", "identifier.gamma_vf", "identifier.weight_bound",
    "identifier.init_range", "probe.amplitude", "probe.decay", "probe.off_after", "probe.shift",
    "solver.method", "solver.step_size", "solver.duration", "solver.record_every", "solver.chunk",
    "solver.compile", "solver.divergence_bound", "solver.checkpoint_every", "log.every",
    "log.tensorboard", "agents", "agent_defaults", "agent_defaults.critic", "bogus",
    "solver.bogus", "agents.1", "agents.1.x0", "agents.1.Q", "agents.1.R", "agents.1.Q_neighbours",
    "agents.1.basis", "agents.1.basis.kind", "agents.1.basis.cross_terms", "agents.1.critic.eta_c",
    "agents.1.critic.nu", "agents.1.critic.forgetting", "agents.1.critic.initial_gain",
    "agents.1.critic.reset_floor", "agents.1.critic.initial_weights", "agents.1.actor.eta_a",
    "agents.1.actor.eta_a1", "agents.1.actor.bound", "agents.1.actor.initial_weights",
    "agents.1.bogus", "agents.2.x0", "agents.2.Q", "agents.2.critic.nu", "agent_defaults.R",
    "agent_defaults.critic.eta_c", "agent_defaults.basis.kind", "agents.1.basis.degree",
    "agents.1.basis.hidden", "agents.1.basis.activation", "agents.1.basis.seed", "agents.1.basis.options",
]
# Bases other than the default quadratic (their sizes differ: list weights then mostly mismatch).
OTHER_BASES = [{"kind": "polynomial", "degree": 3}, {"kind": "polynomial", "degree": 2, "cross_terms": False},
               {"kind": "mlp", "hidden": [3]}, {"kind": "mlp", "hidden": [2, 3], "activation": "tanh"},
               {"kind": "user_basis:LogCosh", "options": {"n_features": 3}}, {"kind": "polynomial"},
               {"kind": "mlp", "hidden": [0]}, {"kind": "nowhere:Basis"}]


@st.composite
def matrices(draw, rows, cols, entries=SMALL):
    return [[draw(entries) for _ in range(cols)] for _ in range(rows)]


@st.composite
def raw_configs(draw):
    N = draw(st.integers(1, 4))
    edge = st.sampled_from([0.0, 0.0, 0.0, 1.0, 0.5, 2.0])
    adjacency = [[0.0 if i == j else draw(edge) for j in range(N)] for i in range(N)]
    pinning = [draw(st.sampled_from([0.0, 1.0, 1.0, 0.5])) for _ in range(N)]
    pinning[0] = draw(st.sampled_from([1.0, 1.0, 1.0, 0.0]))  # often reachable, not always
    raw = {"name": "fuzz", "seed": draw(st.integers(0, 2**32)),
           "dtype": draw(st.sampled_from(["float64", "float64", "float32"])),
           "graph": {"adjacency": adjacency, "pinning": pinning}}
    if draw(st.booleans()):
        n, m = 2, 1
        raw["dynamics"] = {"kind": "paper"}
    else:
        n, m = draw(st.integers(1, 3)), draw(st.integers(1, 2))
        raw["dynamics"] = {"kind": "linear", "A": draw(matrices(n, n)), "B": draw(matrices(n, m))}
    raw["identifier"] = {"kind": draw(st.sampled_from(["dnn", "exact"])),
                         "n_hidden": draw(st.integers(1, 6)),
                         "k_f": draw(st.sampled_from([600.0, 10.0, 1.0]))}
    raw["probe"] = {"amplitude": draw(st.sampled_from([0.0, 0.3, 1.0])),
                    "shift": draw(st.sampled_from([0.0, 1.0]))}
    h = draw(st.sampled_from([1e-3, 5e-4, 2e-3]))
    raw["solver"] = {"method": draw(st.sampled_from(tuple(METHODS))), "step_size": h,
                     "record_every": 10 * h, "chunk": 20 * h, "duration": 40 * h,
                     "compile": False}
    agents = {}
    for i in range(1, N + 1):
        cross_terms = draw(st.booleans())
        # The quadratic basis's size (aci.basis.QuadraticBasis): per block n squares and
        # n(n-1)/2 products, with cross terms n^2 per pair of blocks. Weight lists mostly fit it.
        K = 1 + sum(1 for w in adjacency[i - 1] if w > 0)
        M = K * (n + n * (n - 1) // 2) + (K * (K - 1) // 2 * n * n if cross_terms else 0)
        # Wrong sizes one time in five per list: with four lists per agent and up to four
        # agents, more would leave too few configs that build (seen 12 of 150 at two in five).
        size = st.sampled_from([M] * 8 + [M + 1, max(1, M - 1)])
        weights = st.one_of(st.sampled_from([1.0, 0.0, 0.5]),
                            size.flatmap(lambda k: st.lists(SMALL, min_size=k, max_size=k)))
        agent = {"x0": [draw(SMALL) for _ in range(n)],
                 "Q": draw(st.sampled_from([1.0, 0.5, 2.0])),
                 "R": draw(st.sampled_from([1.0, 0.1])),
                 "basis": draw(st.sampled_from([{"cross_terms": cross_terms}] * 6 + OTHER_BASES)),
                 "critic": {"eta_c": draw(st.sampled_from([20.0, 2.0])),
                            "nu": draw(st.sampled_from([0.005, 0.0005])),
                            "forgetting": draw(st.sampled_from([0.0, 0.0, 0.5])),
                            "initial_gain": draw(st.sampled_from([100.0, 5000.0])),
                            "reset_floor": draw(st.sampled_from([0.0, 50.0])),
                            "initial_weights": draw(weights)},
                 "actor": {"eta_a": draw(st.sampled_from([0.1, 5.0])),
                           "initial_weights": draw(weights)}}
        if draw(st.integers(0, 3)) == 0:  # mostly an in-neighbour of i, sometimes not
            hood = [j + 1 for j, w in enumerate(adjacency[i - 1]) if w > 0]
            # an agent without in-neighbours gets the bad key only sometimes: otherwise most
            # drawn configs are rejected for it and too few are built (seen 12 of 150)
            j = draw(st.sampled_from(hood * 3 + [i] if hood else [i, None, None, None]))
            if j is not None:
                agent["Q_neighbours"] = {j: 0.5}
        agents[i] = agent
    raw["agents"] = agents
    for _ in range(draw(st.sampled_from([0, 0, 1, 2]))):
        corrupt(raw, draw(st.sampled_from(FIELDS)), draw(BAD_VALUES))
    return raw


def corrupt(raw: dict, path: str, value) -> None:
    node = raw
    parts = path.split(".")
    for part in parts[:-1]:
        key = int(part) if part.isdigit() else part
        if not isinstance(node, dict):
            return
        if not isinstance(node.get(key), dict):
            node[key] = {}
        node = node[key]
    if isinstance(node, dict):
        last = parts[-1]
        node[int(last) if last.isdigit() else last] = value


def one_step(raw: dict) -> str:
    try:
        cfg = from_dict(raw)
        ex = build(cfg)
    except ConfigError:
        return "rejected"
    h = cfg.solver.step_size
    # One step, with the gain reset and the divergence check that follow it, in eager mode.
    run_simulation(ex.loop, ex.initial_state, duration=h, method=cfg.solver.method, step_size=h,
                   record_every=h, chunk=h, divergence_bound=cfg.solver.divergence_bound)
    return "built"


@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(raw=raw_configs())
def _builds_or_raises_config_error(raw):
    COUNTS["tried"] += 1
    try:
        COUNTS[one_step(raw)] += 1
    except Exception:
        COUNTS["other"] += 1
        raise


def test_loader_builds_or_raises_config_error():
    COUNTS.clear()
    _builds_or_raises_config_error()
    counts = {k: COUNTS[k] for k in ("tried", "built", "rejected", "other")}
    print(f"\nconfig fuzz: {counts}")
    if os.environ.get("ACI_FUZZ_COUNTS"):
        with open(os.environ["ACI_FUZZ_COUNTS"], "w") as f:
            json.dump(counts, f)
    assert counts["other"] == 0
    assert counts["tried"] == counts["built"] + counts["rejected"]
    # Both outcomes are exercised, or the property says little.
    assert counts["built"] >= MAX_EXAMPLES // 10 and counts["rejected"] >= MAX_EXAMPLES // 10
