"""Python objects where a config takes a name (issue 31): ``dynamics.kind`` a class, an instance or a
pair of functions; ``graph.adjacency`` a NumPy array or a ``networkx.DiGraph``; ``basis.kind`` a
class or an instance. ``config.yaml`` names an importable class; any other object is marked not
reloadable, and a run of it continues only given the object again.

The models are the shipped :class:`aci.models.van_der_pol.VanDerPol`: the same model reached by
another route must give the very same floating-point operations, so the comparisons are exact.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

import aci
from aci.api import run
from aci.basis import QuadraticBasis
from aci.config import ConfigError, load_config
from aci.gauge import GaugeError, gauge_run
from aci.models.van_der_pol import VanDerPol
from aci.sweep_spec import SweepError, load_sweep
from aci.train import main

ADJACENCY = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 2.0, 0.0]]


def config(kind, options=None, **extra) -> dict:
    """Three Van der Pol agents in a chain, 0.05 s at dt = 1e-3 (no startup layer), eager."""
    return {"graph": {"adjacency": ADJACENCY, "pinning": [1.0, 0.0, 0.0]},
            "dynamics": {"kind": kind, "options": options},
            "solver": {"duration": 0.05, "chunk": 0.05, "compile": False, "step_size": 1e-3,
                       "startup_duration": 0.0},
            "log": {"tensorboard": False},
            "agents": {1: {"x0": [0.5, -0.2]}, 2: {"x0": [-0.3, 0.4]}, 3: {"x0": [0.1, 0.2]}}, **extra}


def trajectory(cfg, out):
    return run(cfg, out, figures=False).trajectory.x


def test_a_class_an_instance_and_a_pair_give_the_string_models_trajectory(tmp_path):
    model = VanDerPol(mu=0.5)
    reference = trajectory(config("aci.models.van_der_pol:VanDerPol", {"mu": 0.5}), tmp_path / "string")
    for name, kind, options in (("class", VanDerPol, {"mu": 0.5}), ("instance", model, None),
                                ("pair", (model.drift, model.input_gain), {"n_states": 2})):
        x = trajectory(config(kind, options), tmp_path / name)
        assert np.array_equal(x, reference), name
    assert model.mu == 0.5 and model.theta.dtype == torch.float64  # the user's instance is not the run's


def test_an_importable_class_is_recorded_by_its_name_and_reloads(tmp_path):
    result = run(config(VanDerPol, {"mu": 0.5}), tmp_path / "run", figures=False)
    text = (tmp_path / "run" / "config.yaml").read_text()
    assert "kind: aci.models.van_der_pol:VanDerPol" in text and "not reloadable" not in text
    assert load_config(tmp_path / "run" / "config.yaml") == result.config


def test_a_numpy_or_networkx_graph_is_the_nested_list():
    listed = aci.from_dict(config("van_der_pol"))
    assert aci.from_dict({**config("van_der_pol"), "graph": {"adjacency": np.array(ADJACENCY),
                                                             "pinning": [1.0, 0.0, 0.0]}}) == listed
    nx = pytest.importorskip("networkx")
    digraph = nx.DiGraph()
    digraph.add_nodes_from([3, 1, 2])  # sorted: agent k is node k
    digraph.add_edge(1, 2)  # 2 hears 1: a_21 = 1 (no weight attribute)
    digraph.add_edge(1, 3, weight=0.5)
    digraph.add_edge(2, 3, weight=2.0)
    assert aci.from_dict({**config("van_der_pol"), "graph": {"adjacency": digraph,
                                                             "pinning": [1.0, 0.0, 0.0]}}) == listed
    with pytest.raises(ConfigError, match="must be a DiGraph"):
        aci.from_dict({**config("van_der_pol"), "graph": {"adjacency": nx.Graph(digraph),
                                                          "pinning": [1.0, 0.0, 0.0]}})


def test_a_basis_class_or_instance(tmp_path):
    def with_basis(kind):
        return {**config("van_der_pol"), "agent_defaults": {"basis": {"kind": kind}}}

    by_name = trajectory(with_basis("aci.basis:QuadraticBasis"), tmp_path / "name")
    assert np.array_equal(trajectory(with_basis(QuadraticBasis), tmp_path / "class"), by_name)
    cfg = aci.from_dict({**config("van_der_pol"), "agents": {
        i: {"x0": x0, "basis": {"kind": QuadraticBasis(k, 2)}}
        for i, k, x0 in ((1, 1, [0.5, -0.2]), (2, 2, [-0.3, 0.4]), (3, 3, [0.1, 0.2]))}})
    assert np.array_equal(trajectory(cfg, tmp_path / "instances"), by_name)


def test_a_run_of_an_unnamed_object_continues_only_given_it_again(tmp_path, capsys):
    whole = trajectory(config("van_der_pol"), tmp_path / "whole")
    cfg = aci.from_dict(config(VanDerPol()))
    out = tmp_path / "part"
    assert run(cfg, out, figures=False, stop=lambda: True).status == "interrupted"
    text = (out / "config.yaml").read_text()
    assert "kind: '<not reloadable: VanDerPol instance>'" in text and text.startswith("# Not reloadable")
    with pytest.raises(ConfigError) as err:
        load_config(out / "config.yaml")
    assert len(err.value.messages) == 1 and "dynamics.kind:" in err.value.messages[0]
    assert "give the config holding the object again" in err.value.messages[0]
    assert main(["--resume", str(out), "--quiet", "--no-figures"]) == 2
    assert "give the config holding the object again" in capsys.readouterr().err
    resumed = run(cfg, out, figures=False, resume=True)
    assert resumed.status == "complete" and np.array_equal(resumed.trajectory.x, whole)
    with pytest.raises(GaugeError, match="give the config holding the object again"):
        gauge_run(out)
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"name": "s", "base": str(out / "config.yaml"),
                                     "space": {"agents.2.critic.eta_c": {"uniform": [1.0, 4.0]}},
                                     "objective": {"metric": "total_cost", "mode": "min"}, "trials": 2}))
    with pytest.raises(SweepError, match="base: .*give the config holding the object again"):
        load_sweep(sweep)


def test_the_same_text_with_another_object_is_not_taken_for_another_run(tmp_path):
    """The marker stands for an object of the class; a different class is a different config."""
    out = tmp_path / "part"
    run(aci.from_dict(config(VanDerPol())), out, figures=False, stop=lambda: True)
    model = VanDerPol()
    other = aci.from_dict(config((model.drift, model.input_gain), {"n_states": 2}))
    with pytest.raises(aci.checkpoint.CheckpointError, match="differs from the config"):
        run(other, out, figures=False, resume=True)


def _wide_drift(x):
    return torch.cat([x, x[..., :1]], dim=-1)  # (..., 3) for n = 2


def _gain(x):
    return torch.ones(*x.shape, 1, dtype=x.dtype)


@pytest.mark.parametrize("dynamics, message", [
    ({"kind": object()}, "dynamics.kind: <object instance at 0x"),
    ({"kind": torch.nn.Linear(2, 2)}, "is not a model: give a subclass of aci.dynamics.ControlAffine"),
    ({"kind": (_wide_drift, _gain), "options": {"n_states": 2}},
     "dynamics.kind: <callable pair (_wide_drift, _gain) at 0x"),
    ({"kind": (_wide_drift,)}, "a pair (drift, input_gain) of callables"),
    ({"kind": (VanDerPol().drift, VanDerPol().input_gain)}, "dynamics.options: "),
    ({"kind": VanDerPol(), "options": {"mu": 2.0}}, "dynamics.options: "),
])
def test_a_bad_object_is_one_error_naming_the_key(dynamics, message):
    with pytest.raises(ConfigError) as err:
        aci.from_dict({**config("van_der_pol"), "dynamics": dynamics})
    assert len(err.value.messages) == 1, err.value.messages
    assert message in err.value.messages[0]


def test_an_agents_bad_object_names_the_agent():
    data = config("van_der_pol")
    data["agents"][2]["dynamics"] = {"kind": object()}
    data["agents"][3]["basis"] = {"kind": object()}
    with pytest.raises(ConfigError) as err:
        aci.from_dict(data)
    assert [m.split(":")[0] for m in err.value.messages] == ["agents.2.dynamics.kind"], err.value.messages


def test_a_bad_basis_object_is_one_error_naming_the_key():
    data = {**config("van_der_pol"), "agent_defaults": {"basis": {"kind": dict}}}
    with pytest.raises(ConfigError) as err:
        aci.from_dict(data)
    assert len(err.value.messages) == 1 and err.value.messages[0].startswith(
        "agent_defaults.basis.kind (used by agents 1, 2, 3): ")
    data["agent_defaults"]["basis"]["kind"] = object()
    with pytest.raises(ConfigError, match="not an nn.Module subclass or instance") as err:
        aci.from_dict(data)
    assert len(err.value.messages) == 1


@pytest.mark.parametrize("extra, key", [
    ({"dynamics": {"kind": 5, "options": {"mu": 1.0}}}, "dynamics.kind"),
    ({"agent_defaults": {"basis": {"kind": 5, "degree": 3}}}, "agent_defaults.basis.kind"),
])
def test_a_kind_that_does_not_load_is_not_checked_as_the_default_kind(extra, key):
    """Its block's other fields belong to the kind meant, not to the default put in its place."""
    with pytest.raises(ConfigError) as err:
        aci.from_dict({**config("van_der_pol"), **extra})
    assert err.value.messages == [f"{key}: expected a string, got 5"]
