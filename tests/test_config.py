"""Config validation (aci.config): bad input gives a ConfigError that names the field."""

from __future__ import annotations

import copy
import math
import re

import pytest
import torch
import yaml
from conftest import FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING, ROOT

from aci.basis import BASES, QuadraticBasis
from aci.config import (
    ConfigError,
    ExperimentConfig,
    apply_overrides,
    from_dict,
    load_config,
    load_raw,
)

SINGLE = ROOT / "configs" / "single_agent.yaml"


@pytest.fixture
def raw():
    return load_raw(SINGLE)


def linear(raw, A=((0.0, 1.0), (-1.0, 0.0)), B=((0.0,), (1.0,))):
    raw = copy.deepcopy(raw)
    raw["dynamics"] = {"kind": "linear", "A": [list(r) for r in A], "B": [list(r) for r in B]}
    return raw


def error_of(data) -> str:
    with pytest.raises(ConfigError) as info:
        from_dict(data)
    return str(info.value)


def test_the_shipped_config_is_valid(raw):
    cfg = from_dict(raw)
    assert isinstance(cfg, ExperimentConfig)
    assert cfg.n_agents == 1
    assert cfg.agents[0].critic.eta_c == 2.0 and cfg.agents[0].basis.cross_terms is False


@pytest.mark.parametrize("path, key, valid", [
    ((), "solvr", "solver"),
    (("solver",), "stepsize", "step_size"),
    (("agents", 1, "critic"), "etac", "eta_c"),
    (("agents", 1), "q", "Q_neighbours"),
    (("identifier",), "kf", "k_f"),
])
def test_unknown_keys_are_named_with_the_valid_ones(raw, path, key, valid):
    node = raw
    for p in path:
        node = node[p]
    node[key] = 1
    msg = error_of(raw)
    assert repr(key) in msg
    assert "valid keys" in msg and valid in msg
    where = ".".join(str(p) for p in path)
    if where:
        assert where in msg


def test_an_unknown_top_level_key_lists_agent_defaults_as_valid(raw):
    raw["agent_default"] = {"Q": 1.0}
    msg = error_of(raw)
    valid = msg.split("valid keys: ")[1].split(", ")
    assert "agent_defaults" in valid and "agents" in valid and "solver" in valid, msg


def test_unknown_agent_default_key(raw):
    raw["agent_defaults"] = {"critic": {"eta": 1.0}}
    msg = error_of(raw)
    # Named where it is written (issue 13 item 7): agent 1's block does not contain it.
    assert "'eta'" in msg and "agent_defaults.critic" in msg and "eta_c" in msg
    assert "agents.1" not in msg


@pytest.mark.parametrize("field, value, fragment", [
    ("Q", [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "expected a 2 x 2 matrix"),
    ("Q", [1.0, 2.0], "2-d"),
    ("R", [[1, 0], [0, 1]], "expected a 1 x 1 matrix"),
    ("Q", [[1.0, 0.5], [0.0, 1.0]], "symmetric"),
    ("Q", [[1.0, 0.0], [0.0, -1.0]], "positive definite"),
    ("Q", [[1.0, 2.0], [2.0, 1.0]], "positive definite"),  # symmetric, eigenvalues 3 and -1
    ("Q", 0.0, "positive definite"),
    ("R", -1.0, "positive definite"),
    ("R", [[0.0]], "positive definite"),
    ("Q", "identity", "matrix of numbers"),
    ("x0", [1.0, 2.0, 3.0], "expected 2 entries"),
])
def test_bad_cost_matrices_and_states(raw, field, value, fragment):
    raw["agents"][1][field] = value
    msg = error_of(raw)
    assert f"agents.1.{field}" in msg and fragment in msg


def test_linear_dynamics_shapes(raw):
    from_dict(linear(raw))  # the base case is valid
    msg = error_of(linear(raw, B=((0.0,), (1.0,), (2.0,))))
    assert "dynamics.B" in msg and "2 rows" in msg
    msg = error_of(linear(raw, A=((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))))
    assert "dynamics.A" in msg and "square" in msg
    bad = linear(raw)
    del bad["dynamics"]["B"]
    assert "dynamics.B: missing" in error_of(bad)
    # A 3-state linear agent: x0 and Q must follow n = 3.
    three = linear(raw, A=((0, 1, 0), (0, 0, 1), (-1, -1, -1)), B=((0,), (0,), (1,)))
    msg = error_of(three)
    assert "agents.1.x0" in msg and "3 entries" in msg
    three["agents"][1]["x0"] = [1.0, 0.0, 0.0]
    three["agents"][1]["critic"]["initial_weights"] = 1.0
    three["agents"][1]["actor"]["initial_weights"] = 1.0
    cfg = from_dict(three)
    assert cfg.agents[0].x0 == [1.0, 0.0, 0.0]
    # A and B of the paper's agent are refused.
    bad = copy.deepcopy(raw)
    bad["dynamics"]["A"] = [[0.0]]
    assert "only for kind: linear" in error_of(bad)


def test_neighbour_cost_must_be_spd_and_a_neighbour():
    base = five_agent_raw()
    from_dict(base)
    bad = copy.deepcopy(base)
    bad["agents"][3]["Q_neighbours"] = {1: [[1.0, 0.0], [0.0, -2.0]]}
    msg = error_of(bad)
    assert "agents.3.Q_neighbours.1" in msg and "positive definite" in msg
    bad = copy.deepcopy(base)
    bad["agents"][5]["Q_neighbours"] = {4: 1.0}  # the table's "Q_54": 4 is no neighbour of 5
    msg = error_of(bad)
    assert "agents.5.Q_neighbours" in msg and "[2]" in msg


def test_a_minimal_config_gets_the_five_agent_integration_probe_and_logging():
    """Graph and agents alone resolve to configs/five_agents.yaml's settings for the seed's method
    (issue 30 item 12): split_rk4 at its step with its startup layer, its duration, records,
    chunks, probe and log. Read from the file, so that the two cannot drift apart."""
    five = load_config(ROOT / "configs" / "five_agents.yaml")
    minimal = from_dict(five_agent_raw())
    for name in ("method", "step_size", "startup_duration", "startup_substeps", "duration",
                 "record_every", "chunk"):
        assert getattr(minimal.solver, name) == getattr(five.solver, name), name
    # compile: the file says true; the default auto compiles where the run is long enough to
    # repay it (30 s at 5e-4 is), and says so.
    assert minimal.log == five.log
    for name in ("decay", "off_after", "shift"):
        assert getattr(minimal.probe, name) == getattr(five.probe, name), name
    # One amplitude for every agent: the file's, but for agent 2 (gamma(0) = 5000 I), amplitude 1.
    amplitudes = list(five.probe.amplitude)
    assert minimal.probe.amplitude == max(set(amplitudes), key=amplitudes.count) == 0.3
    assert amplitudes.count(0.3) == 4


def test_the_default_startup_layer_that_does_not_fit_says_it_is_the_default():
    """A config that never writes solver.startup_duration meets the default's 20 ms layer when its
    step does not divide it: the error names the default and the way out (issue 30 item 12)."""
    raw = five_agent_raw()
    raw["solver"] = {"step_size": 0.05, "record_every": 0.05, "chunk": 0.05, "duration": 1.0}
    with pytest.raises(ConfigError) as err:
        from_dict(raw)
    message = next(m for m in err.value.messages if m.startswith("solver.startup_duration"))
    assert "the default startup layer" in message and "solver.startup_duration: 0" in message
    raw["solver"]["startup_duration"] = 0.07  # written by the user: no claim that it is the default
    with pytest.raises(ConfigError) as err:
        from_dict(raw)
    message = next(m for m in err.value.messages if m.startswith("solver.startup_duration"))
    assert "default" not in message
    raw["solver"]["startup_duration"] = 0.0
    assert from_dict(raw).solver.startup_duration == 0.0


def five_agent_raw():
    agents = {i: {"x0": [0.0, 0.0]} for i in range(1, 6)}
    agents[1]["Q_neighbours"] = {3: 0.5}
    agents[3]["Q_neighbours"] = {1: 0.5}
    return {"graph": {"adjacency": FIVE_AGENT_ADJACENCY.tolist(),
                      "pinning": FIVE_AGENT_PINNING.tolist()},
            "agents": agents}


@pytest.mark.parametrize("adjacency, pinning, unreachable", [
    ([[0, 0], [0, 0]], [1, 0], "[2]"),
    ([[0, 1], [1, 0]], [0, 0], "[1, 2]"),
    (FIVE_AGENT_ADJACENCY.tolist(), [1, 0, 0, 0, 0], "[2, 5]"),
])
def test_unreachable_agent(raw, adjacency, pinning, unreachable):
    n = len(pinning)
    raw["graph"] = {"adjacency": adjacency, "pinning": pinning}
    raw["agents"] = {i: {"x0": [0.0, 0.0]} for i in range(1, n + 1)}
    msg = error_of(raw)
    assert msg.startswith("graph:") and "reachable" in msg
    assert re.search(r"agents (\[[\d, ]*\])", msg).group(1) == unreachable


def test_agents_must_match_the_graph(raw):
    raw["agents"][2] = {"x0": [0.0, 0.0]}
    msg = error_of(raw)
    assert "agents" in msg and "1 agents" in msg


@pytest.mark.parametrize("part", ["critic", "actor"])
@pytest.mark.parametrize("weights, size", [([1.0, 2.0], 2), ([1.0] * 4, 4), ([[1.0, 2.0, 3.0]], None)])
def test_initial_weights_must_fit_the_basis(raw, part, weights, size):
    raw["agents"][1][part]["initial_weights"] = weights
    msg = error_of(raw)
    assert f"agents.1.{part}.initial_weights" in msg
    if size is not None:
        # The single agent's basis [e1^2, e2^2, e1 e2] has 3 functions.
        assert "3 functions" in msg and f"got {size}" in msg


def test_initial_weights_follow_the_basis_size():
    raw = five_agent_raw()
    raw["agents"][3]["critic"] = {"initial_weights": [1.0] * 10}  # 10 monomials with cross terms
    from_dict(raw)
    raw["agents"][3]["basis"] = {"cross_terms": False}  # now 6
    msg = error_of(raw)
    assert "agents.3.critic.initial_weights" in msg and "6 functions" in msg


@pytest.mark.parametrize("value", [0.0, -1e-3])
def test_non_positive_step_size(raw, value):
    raw["solver"]["step_size"] = value
    msg = error_of(raw)
    assert "solver.step_size" in msg and "positive" in msg


@pytest.mark.parametrize("field, value", [("duration", 0.0), ("record_every", -1.0),
                                          ("chunk", 0.0)])
def test_non_positive_solver_times(raw, field, value):
    raw["solver"][field] = value
    assert f"solver.{field}" in error_of(raw)


@pytest.mark.parametrize("settings, fragment", [
    ({"startup_duration": -0.01}, "non-negative"),
    ({"startup_duration": 0.01025}, "multiple of step_size"),
    ({"startup_duration": 1e3}, "must not exceed duration"),
    ({"startup_substeps": 0}, "integer in [1, 1e6]"),
])
def test_bad_startup_layer(raw, settings, fragment):
    raw["solver"].update(settings)
    msg = error_of(raw)
    assert f"solver.{next(iter(settings))}" in msg and fragment in msg, msg


def test_record_every_must_be_a_multiple_of_the_step(raw):
    raw["solver"]["record_every"] = 0.0103
    msg = error_of(raw)
    assert "solver.record_every" in msg and "multiple" in msg


@pytest.mark.parametrize("value", [1.0, 1.5, -0.1, float("nan")])
def test_forgetting_outside_unit_interval(raw, value):
    raw["agents"][1]["critic"]["forgetting"] = value
    msg = error_of(raw)
    assert "agents.1.critic.forgetting" in msg


def test_forgetting_edge_values_are_valid(raw):
    for value in (0.0, 0.999):
        raw["agents"][1]["critic"]["forgetting"] = value
        assert from_dict(raw).agents[0].critic.forgetting == value


@pytest.mark.parametrize("section, field, value, fragment", [
    ("solver", "method", "rk45", "solver.method"),
    ("identifier", "kind", "magic", "identifier.kind"),
    ("identifier", "k_f", -1.0, "identifier.k_f"),
    ("identifier", "n_hidden", 2.5, "identifier.n_hidden"),
    ("probe", "amplitude", -1.0, "probe.amplitude"),
    ("solver", "step_size", "fast", "solver.step_size"),
    ("solver", "compile", "yes", "solver.compile"),
])
def test_other_bad_values_name_the_field(raw, section, field, value, fragment):
    raw[section][field] = value
    assert fragment in error_of(raw)


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("solver: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


# ----------------------------------------------------------------------------- --set overrides
def test_overrides(raw):
    out = apply_overrides(raw, ["agents.1.critic.eta_c=3", "solver.step_size=1e-3",
                                "agents.1.x0=[0.5, -0.25]", "probe.off_after=.inf",
                                "agents.1.basis.cross_terms=true", "name=renamed"])
    assert raw["agents"][1]["critic"]["eta_c"] == 2.0  # the input is not modified
    cfg = from_dict(out)
    assert cfg.agents[0].critic.eta_c == 3.0 and isinstance(cfg.agents[0].critic.eta_c, float)
    assert cfg.solver.step_size == 1e-3
    assert cfg.agents[0].x0 == [0.5, -0.25]
    assert math.isinf(cfg.probe.off_after)
    assert cfg.agents[0].basis.cross_terms is True
    assert cfg.name == "renamed"


def test_override_through_load_config_and_new_sections():
    cfg = load_config(SINGLE, ["agents.1.critic.eta_c=3", "agent_defaults.actor.eta_a=7",
                               "agents.1.actor.eta_a=0.5"])
    assert cfg.agents[0].critic.eta_c == 3.0
    assert cfg.agents[0].actor.eta_a == 0.5  # the agent's own value beats agent_defaults
    cfg = load_config(SINGLE, ["agent_defaults.critic.forgetting=0.25"])
    assert cfg.agents[0].critic.forgetting == 0.0  # the YAML file sets it for agent 1
    with pytest.raises(ConfigError, match="'lambda_min'"):
        load_config(SINGLE, ["agent_defaults.critic.lambda_min=1"])


def test_agent_defaults_fill_in_missing_agent_keys():
    raw = five_agent_raw()
    raw["agent_defaults"] = {"critic": {"eta_c": 7.0}, "R": 2.0}
    raw["agents"][2]["critic"] = {"eta_c": 3.0}
    cfg = from_dict(raw)
    assert [a.critic.eta_c for a in cfg.agents] == [7.0, 3.0, 7.0, 7.0, 7.0]
    assert all(a.R == 2.0 for a in cfg.agents)
    cfg = from_dict(apply_overrides(raw, ["agents.4.critic.eta_c=1"]))
    assert [a.critic.eta_c for a in cfg.agents] == [7.0, 3.0, 7.0, 1.0, 7.0]


def test_explicit_null_is_an_error_not_a_default():
    with pytest.raises(ConfigError, match="agents.1.critic.nu: expected a number, got None"):
        load_config(SINGLE, ["agent_defaults.critic.nu=0.01", "agents.1.critic.nu=null"])


def test_numbers_without_a_dot_are_numbers(tmp_path):
    # YAML 1.1 (PyYAML) reads 1e-3 as a string; the CLI's own --help example uses it.
    cfg = load_config(SINGLE, ["solver.step_size=1e-3", "agents.1.critic.nu=5E-3"])
    assert cfg.solver.step_size == 1e-3 and cfg.agents[0].critic.nu == 5e-3
    path = tmp_path / "c.yaml"
    path.write_text(SINGLE.read_text().replace("step_size: 5.0e-4", "step_size: 5e-4"))
    assert load_config(path).solver.step_size == 5e-4


@pytest.mark.parametrize("override, fragment", [
    ("solver.step_size", "KEY=VALUE"),
    ("solver.stepsize=1e-3", "'stepsize'"),
    ("name.sub=1", "not a section"),
    ("agents.1.critic.eta_c=-3", "agents.1.critic.eta_c"),
])
def test_bad_overrides(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(SINGLE, [override])
    assert fragment in str(info.value)


# ----------------------------------------------------------------------------- graph entries
@pytest.mark.parametrize("adjacency, pinning, fragment", [
    ([[0, 1], [1, 1]], [1, 0], "graph.adjacency: self-loops are not allowed (a_22 = 1)"),
    ([[0, -1], [1, 0]], [1, 0], "graph.adjacency: edge weights must be non-negative"),
    ([[0, 1], [1, 0]], [1, -0.5], "graph.pinning: pinning gains must be non-negative"),
    ([[0, 1], [1, 0]], [1, 0, 0], "graph.pinning: needs one gain a_i0 per agent (2"),
    ([[0, 1, 0], [1, 0, 0]], [1, 0], "graph.adjacency: must be a square N x N matrix"),
    ([[0, 1], [1, 0]], [float("inf"), 0], "graph.pinning: entries must be finite"),
    # a ragged matrix names the rows that are not N long (issue 30 item 11)
    ([[0, 1], [1]], [1, 0], "graph.adjacency: the rows differ in length (row 2 has 1 entry); a "
                            "square N x N matrix of N = 2 rows needs 2 entries in each"),
    ([[0, 1, 0], [1, 0]], [1, 0], "graph.adjacency: the rows differ in length (row 1 has 3 entries)"),
    ([[0, 1], 1], [1, 0], "graph.adjacency: the rows differ in length (row 2 is 1, not a list)"),
])
def test_bad_graph_entries_are_named_with_their_value(raw, adjacency, pinning, fragment):
    raw["graph"] = {"adjacency": adjacency, "pinning": pinning}
    raw["agents"] = {1: raw["agents"][1], 2: {"x0": [0.0, 0.0]}}
    msg = error_of(raw)
    assert msg.startswith(fragment), msg
    if "non-negative" in fragment:
        assert ("a_12 = -1" if "adjacency" in fragment else "a_20 = -0.5") in msg


# ----------------------------------------------------------------------------- values and ranges
@pytest.mark.parametrize("override, fragment", [
    ("identifier.k_f=.inf", "identifier.k_f: must be finite and positive, got inf"),
    ("agents.1.critic.eta_c=0", "agents.1.critic.eta_c: must be positive, got 0.0"),
    ("agents.1.critic.nu=-1", "agents.1.critic.nu: must be positive, got -1.0"),
    ("agents.1.critic.initial_gain=.inf", "agents.1.critic.initial_gain: must be finite"),
    ("agents.1.actor.eta_a=.inf", "agents.1.actor.eta_a: must be finite"),
    ("agents.1.critic.initial_weights=.inf", "agents.1.critic.initial_weights: must be finite"),
    ("agents.1.actor.bound=1", "agents.1.actor.initial_weights: ||Wa(0)|| = 1.732"),
    ("agents.1.Q=.inf", "agents.1.Q: must be finite"),
    ("solver.duration=.inf", "solver.duration: must be finite and positive"),
    ("solver.step_size=.inf", "solver.step_size: must be finite and positive"),
    ("solver.checkpoint_every=-1", "solver.checkpoint_every: must be a number of chunks >= 0"),
    ("solver.checkpoint_every=1.5", "solver.checkpoint_every: expected an integer"),
    ("log.every=0", "log.every: must be a number of records >= 1, got 0"),
    ("probe.decay=.inf", "probe.decay: must be finite"),
    ("probe.shift=.inf", "probe.shift: must be finite, got inf"),
    ("seed=-1", "seed: must be an integer in [0, 2**64), got -1"),
    ("seed=18446744073709551616", "seed: must be an integer in [0, 2**64)"),
    ("name=a/b", "name: must be a non-empty file name without path separators"),
    ("name=''", "name: must be a non-empty file name"),
    ("device=gpu0", "device: not a torch device, got 'gpu0'"),
    ("identifier.k_f=" + "9" * 400, "identifier.k_f: " + "9" * 400 + " is too large"),
    ("agents.1.basis.kind=cubic", "agents.1.basis.kind: unknown 'cubic'; valid: quadratic, polynomial, mlp, "
                                  "even_powers, or a user class 'module:Class'"),
    ("identifier.n_hidden=" + "1" * 30, "identifier.n_hidden: must lie in [1, 1000], got 111"),
    ("identifier.n_hidden=0", "identifier.n_hidden: must lie in [1, 1000], got 0"),
])
def test_bad_values_name_field_value_and_valid_range(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(SINGLE, [override])
    assert str(info.value).startswith(fragment), str(info.value)


def test_inf_is_valid_where_a_bound_may_be_off():
    cfg = load_config(SINGLE, ["solver.divergence_bound=.inf", "agents.1.actor.bound=.inf",
                               "identifier.weight_bound=.inf"])
    assert math.isinf(cfg.solver.divergence_bound) and math.isinf(cfg.agents[0].actor.bound)


def test_linear_dynamics_need_an_input(raw):
    msg = error_of(linear(raw, B=((), ())))
    assert msg.startswith("dynamics.B: needs at least one column")


@pytest.mark.parametrize("agents, fragment", [
    ({1.5: {"x0": [0.0, 0.0]}}, "agents: keys are agent numbers 1..1, got 1.5"),
    ({True: {"x0": [0.0, 0.0]}}, "agents: keys are agent numbers 1..1, got True"),
    ({1: 5}, "agents.1: expected a mapping of settings"),
    ([[1.0, 2.0]], "agents.1: expected a mapping of settings"),
])
def test_bad_agent_entries(raw, agents, fragment):
    raw["agents"] = agents
    assert error_of(raw).startswith(fragment)


def test_q_neighbours_keys_are_agent_numbers_not_booleans():
    raw = five_agent_raw()
    raw["agents"][3]["Q_neighbours"] = {True: 0.5}  # True == 1, the neighbour, by accident
    assert "agents.3.Q_neighbours: key True" in error_of(raw)


class _ShiftedQuadratic(torch.nn.Module):
    """A basis with a constant feature: not zero at the origin."""

    def __init__(self, n_blocks, n_states, *, dtype=torch.float64):
        super().__init__()
        self.quadratic = QuadraticBasis(n_blocks, n_states, cross_terms=False, dtype=dtype)

    def forward(self, E):
        sigma = self.quadratic(E)
        return torch.cat([sigma, torch.ones_like(sigma[..., :1])], dim=-1)


def test_a_basis_must_vanish_at_the_origin(raw, monkeypatch):
    monkeypatch.setitem(BASES, "shifted", lambda cfg, k, n, dtype: _ShiftedQuadratic(k, n, dtype=dtype))
    raw["agents"][1]["basis"] = {"kind": "shifted"}
    raw["agents"][1]["critic"]["initial_weights"] = 1.0
    raw["agents"][1]["actor"]["initial_weights"] = 1.0
    msg = error_of(raw)
    assert msg.startswith("agents.1.basis.kind: the basis 'shifted' is not zero at the origin")
    assert "sigma(0) = [0.0, 0.0, 0.0, 1.0]" in msg


def test_the_basis_size_comes_from_the_basis(raw, monkeypatch):
    # A registered basis is sized by evaluating it, not by the quadratic monomial count.
    class Wider(_ShiftedQuadratic):
        def forward(self, E):
            sigma = self.quadratic(E)
            return torch.cat([sigma, sigma[..., :1] ** 2], dim=-1)  # 4 functions, zero at 0

    monkeypatch.setitem(BASES, "wider", lambda cfg, k, n, dtype: Wider(k, n, dtype=dtype))
    raw["agents"][1]["basis"] = {"kind": "wider"}
    raw["agents"][1]["critic"]["initial_weights"] = [1.0, 1.0, 1.0]
    assert "4 functions" in error_of(raw)
    raw["agents"][1]["critic"]["initial_weights"] = [1.0] * 4
    raw["agents"][1]["actor"]["initial_weights"] = 0.5
    from_dict(raw)


def test_an_unavailable_device_is_a_config_error_at_build():
    from aci.experiment import build

    cfg = load_config(SINGLE, ["device=cuda:99"])  # a valid device name that no machine has
    with pytest.raises(ConfigError, match=r"device: 'cuda:99' is not available"):
        build(cfg)


def test_matrices_and_weights_written_without_a_dot_are_numbers():
    # YAML 1.1 reads 1e-3 as a string, for fields of any type.
    from aci.experiment import build

    cfg = load_config(SINGLE, ["agents.1.R=1e-3", "agents.1.critic.initial_weights=1e-1"])
    assert cfg.agents[0].R == "1e-3"  # kept as written (config.yaml round-trips it) ...
    loop = build(cfg).loop  # ... and read as the number
    assert float(loop.input_weights[0, 0, 0]) == 1e-3


def test_a_key_given_twice_is_an_error_naming_both_lines(tmp_path):
    path = tmp_path / "dup.yaml"
    path.write_text("name: a\nsolver:\n  step_size: 1.0e-3\n  duration: 1.0\n  step_size: 2.0e-3\n"
                    "agents:\n  1: {x0: [1.0, 2.0]}\n")
    with pytest.raises(ConfigError, match=r"line 5: the key 'step_size' appears twice .*line 3"):
        load_config(path)


def test_yaml_merge_keys_may_still_be_overridden(tmp_path):
    path = tmp_path / "merge.yaml"
    path.write_text("name: a\nsolver:\n  <<: {step_size: 1.0e-3, duration: 1.0}\n  duration: 2.0\n"
                    "agents:\n  1: {x0: [1.0, 2.0]}\n")
    cfg = load_config(path)
    assert cfg.solver.duration == 2.0 and cfg.solver.step_size == 1e-3


# ---------------------------------------------------------------------------- basis kinds
@pytest.mark.parametrize("overrides, fragment", [
    (["agents.1.basis.kind=polynomial"], "agents.1.basis.degree: missing: kind polynomial needs"),
    (["agents.1.basis.kind=polynomial", "agents.1.basis.degree=1"],
     "agents.1.basis.degree: must be an integer >= 2 (monomials of degree 2..degree; no linear terms), got 1"),
    (["agents.1.basis.kind=polynomial", "agents.1.basis.degree=2.5"], "agents.1.basis.degree: must be an integer"),
    (["agents.1.basis.kind=polynomial", "agents.1.basis.degree=true"], "agents.1.basis.degree: must be an integer"),
    (["agents.1.basis.kind=polynomial", "agents.1.basis.degree=100"],
     "agents.1.basis.degree: degree 100 gives more than 2000 monomials"),
    (["agents.1.basis.kind=mlp"], "agents.1.basis.hidden: missing: kind mlp needs the hidden widths"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[]"], "agents.1.basis.hidden: must be a non-empty list"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[8, 0]"],
     "agents.1.basis.hidden: must be a non-empty list of integer widths in [1, 2000], got [8, 0]"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[8.5]"], "agents.1.basis.hidden: must be a non-empty"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=wide"], "agents.1.basis.hidden: must be a non-empty"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[8]", "agents.1.basis.activation=relu"],
     "agents.1.basis.activation: unknown 'relu' (relu is not continuously differentiable); valid: tanh, "
     "sigmoid, softplus, silu, gelu"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[8]", "agents.1.basis.activation=swish"],
     "agents.1.basis.activation: unknown 'swish'; valid: tanh"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[8]", "agents.1.basis.seed=-1"],
     "agents.1.basis.seed: must be an integer in [0, 2**63), got -1"),
    (["agents.1.basis.degree=3"], "agents.1.basis.degree: not used by basis kind 'quadratic' (got 3); remove it"),
    (["agents.1.basis.kind=polynomial", "agents.1.basis.degree=3", "agents.1.basis.hidden=[4]"],
     "agents.1.basis.hidden: not used by basis kind 'polynomial'"),
    (["agents.1.basis.kind=mlp", "agents.1.basis.hidden=[4]", "agents.1.basis.options={a: 1}"],
     "agents.1.basis.options: not used by basis kind 'mlp'"),
    (["agents.1.basis.kind=user_basis:LogCosh", "agents.1.basis.seed=1"],
     "agents.1.basis.seed: not used by basis kind 'user_basis:LogCosh'"),
    (["agents.1.basis.width=3"], "unknown key 'width' in agents.1.basis; valid keys: kind, cross_terms, degree, "
                                 "hidden, activation, seed, options"),
    (["agents.1.basis.kind=no_such_module_xyz:Basis"],
     "agents.1.basis.kind: cannot import module 'no_such_module_xyz' for the basis 'no_such_module_xyz:Basis': "
     "ModuleNotFoundError: No module named 'no_such_module_xyz'"),
    (["agents.1.basis.kind=user_basis:Missing"], "agents.1.basis.kind: module 'user_basis' has no attribute 'Missing'"),
    (["agents.1.basis.kind=user_basis:NotAModule"],
     "agents.1.basis.kind: 'user_basis:NotAModule' is not an nn.Module subclass"),
    (["agents.1.basis.kind='user_basis:'"], "agents.1.basis.kind: 'user_basis:': a user class is given as "
                                            "'module:Class'"),
    (["agents.1.basis.kind=':LogCosh'"], "agents.1.basis.kind: ':LogCosh': a user class is given as"),
    (["agents.1.basis.kind=user_basis:LogCosh", "agents.1.basis.options={width: 3}"],
     "agents.1.basis.options: LogCosh(1, 2, **{'width': 3}) failed: TypeError:"),
    (["agents.1.basis.kind=user_basis:LogCosh", "agents.1.basis.options=[3]"],
     "agents.1.basis.options: must be a mapping of keyword arguments"),
    (["agents.1.basis.kind=user_basis:BatchMixing"], "agents.1.basis.kind: the basis 'user_basis:BatchMixing' "
                                                     "must act on the last axis, row by row"),
    (["agents.1.basis.kind=user_basis:Duplicated"],
     "agents.1.basis.kind: the basis 'user_basis:Duplicated' has linearly dependent features: rank 2 of 3"),
])
def test_bad_basis_settings_name_the_field(overrides, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(SINGLE, overrides)
    assert str(info.value).startswith(fragment), str(info.value)


def test_a_basis_with_a_gradient_at_the_origin_is_rejected(raw, monkeypatch):
    # A registry entry that bypasses the centring: a linear feature next to the quadratic ones.
    class WithLinear(_ShiftedQuadratic):
        def forward(self, E):
            return torch.cat([self.quadratic(E), E[..., :1]], dim=-1)

    monkeypatch.setitem(BASES, "linear", lambda cfg, k, n, dtype: WithLinear(k, n, dtype=dtype))
    raw["agents"][1]["basis"] = {"kind": "linear"}
    msg = error_of(raw)
    assert msg.startswith("agents.1.basis.kind: the basis 'linear' has a non-zero gradient at the origin "
                          "(max |d sigma / d E (0)| = 1)"), msg


@pytest.mark.parametrize("basis, size", [
    ({"kind": "polynomial", "degree": 4, "cross_terms": False}, 12),
    ({"kind": "mlp", "hidden": [16, 8], "activation": "gelu", "seed": 4}, 8),
    ({"kind": "user_basis:LogCosh", "options": {"n_features": 5}}, 5),
])
def test_basis_kinds_load_and_round_trip(raw, basis, size):
    raw["agents"][1]["basis"] = basis
    cfg = from_dict(raw)
    from aci.experiment import build

    assert build(cfg).n_basis_per_agent == [size]
    again = from_dict(yaml.safe_load(cfg.to_yaml()))
    assert again == cfg


# ----------------------------------------------------------------------------- issue 13 (3, 4, 7)
FIVE = ROOT / "configs" / "five_agents.yaml"


def test_a_neighbour_key_added_by_override_is_the_agent_number():
    """``--set agents.5.Q_neighbours.2=0.1`` where agent 5's file has no Q_neighbours: the new
    key is the agent number 2 (as ``2:`` in a file), not the string '2'."""
    raw = load_raw(FIVE)
    del raw["agents"][5]["Q_neighbours"]
    cfg = from_dict(apply_overrides(raw, ["agents.5.Q_neighbours.2=0.1"]))
    assert cfg.agents[4].Q_neighbours == {2: 0.1}


@pytest.mark.parametrize("bound, valid", [(0.5, False), (math.sqrt(12) - 1e-9, False),
                                          (math.sqrt(12), True), (math.inf, True)])
def test_identifier_weight_bound_must_contain_every_initial_draw(raw, bound, valid):
    """Uniform entries in [-1, 1] give ||What_f||_F up to sqrt((M_f + 1) n) = sqrt(12) for
    M_f = 5, n = 2: a smaller bound could start the projection outside its ball."""
    raw["identifier"].update(weight_bound=bound, init_range=1.0, n_hidden=5)
    if valid:
        from_dict(raw)
    else:
        msg = error_of(raw)
        assert msg.startswith("identifier.weight_bound") and "sqrt(6 * 2)" in msg
        assert "3.464" in msg


def test_malformed_yaml_in_an_override_is_a_config_error():
    with pytest.raises(ConfigError) as info:
        load_config(SINGLE, ["solver.duration=[1,2"])
    msg = str(info.value)
    assert "--set 'solver.duration=[1,2'" in msg and "not valid YAML" in msg
    assert "<unicode string>" not in msg


def test_cli_malformed_override_exits_2_without_traceback(tmp_path, capsys):
    from aci.train import main

    assert main(["--config", str(SINGLE), "--set", "solver.duration=[1,2", "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "solver.duration" in err and "Traceback" not in err


def test_a_yaml_error_in_a_file_names_the_file_and_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsolver:\n  duration: [1, 2\n  step_size: 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    msg = str(info.value)
    assert "<unicode string>" not in msg
    assert msg.startswith(f"{bad}:")
    line = int(msg[len(str(bad)) + 1:].split(":")[0])
    assert line in (3, 4)  # PyYAML marks where it noticed the unclosed bracket


def test_a_bad_agent_default_is_reported_under_agent_defaults():
    raw = load_raw(FIVE)
    raw["agent_defaults"]["critic"]["nu"] = -1.0  # agents 1 and 5 set their own nu
    msg = error_of(raw)
    assert "agent_defaults.critic.nu (used by agents 2, 3, 4): must be positive" in msg
    assert "agents.2.critic.nu" not in msg
    assert len(msg.splitlines()) == 1


def test_independent_errors_are_reported_together():
    raw = load_raw(FIVE)
    raw["solver"]["step_size"] = -1.0
    raw["identifier"]["k_f"] = -600
    raw["agents"][1]["x0"] = [1.0, 2.0, 3.0]
    raw["agents"][3]["Q_neighbours"] = {2: 0.5}
    raw["agents"][4]["critic"]["initial_weights"] = [1.0, 2.0]
    raw["agents"][5]["critic"]["etac"] = 1.0
    with pytest.raises(ConfigError) as info:
        from_dict(raw)
    messages = info.value.messages
    for fragment in ("solver.step_size", "identifier.k_f", "agents.1.x0",
                     "agents.3.Q_neighbours: key 2", "agents.4.critic.initial_weights", "'etac'"):
        assert sum(fragment in m for m in messages) == 1, (fragment, messages)
    assert str(info.value) == "\n".join(messages)
