"""Explicit messages (aci.channels): config errors, held and delayed values, the one-step limit,
resume, and the ideal path untouched."""

from __future__ import annotations

import pytest
from conftest import ROOT

from aci.config import ConfigError, load_config

FIVE = str(ROOT / "configs" / "five_agents.yaml")
FIVE_X = str(ROOT / "configs" / "five_agents_extrapolation.yaml")


@pytest.mark.parametrize("overrides, field, hint", [
    (["network.period=0.01", "network.loss=1.0"], "network.loss", "[0, 1)"),
    (["network.period=0.01", "network.loss=-0.1"], "network.loss", "[0, 1)"),
    (["network.period=0.01", "network.delay=0.015"], "network.delay", "whole number of network.period"),
    (["network.period=0.01", "network.delay=-0.01"], "network.delay", "non-negative"),
    (["network.period=0.0015"], "network.period", "whole number of solver.step_size"),
    (["network.period=0"], "network.period", "positive"),
    (["network.loss=0.2"], "network.loss", "needs a message period"),
    (["network.delay=0.05"], "network.delay", "needs a message period"),
    (["network.period=0.01", "network.seed=-1"], "network.seed", "integer"),
    (["network.period=0.01", "identifier.kind=concurrent"], "identifier.kind", "not relayed"),
    (["network.period=0.01", "extrapolation.stability_gate=true"], "extrapolation.stability_gate",
     "network.period: null"),
])
def test_bad_network_fields_give_one_config_error(overrides, field, hint):
    with pytest.raises(ConfigError) as err:
        load_config(FIVE_X, overrides)
    assert len(err.value.messages) == 1, err.value.messages
    message = err.value.messages[0]
    assert message.startswith(field) and hint in message, message


@pytest.mark.parametrize("overrides", [
    ["network.period=0.01", "network.loss=0.2", "network.delay=0.05"],
    ["network.period=0.001"],
])
def test_valid_network_fields_load(overrides):
    cfg = load_config(FIVE_X, overrides)
    assert cfg.network.period is not None and cfg.network.faulty


def test_the_seed_method_accepts_a_learnt_identifier():
    """Without extrapolation nothing of another agent's model is read: the DNN identifier of
    configs/five_agents.yaml loads with a message period."""
    cfg = load_config(FIVE, ["network.period=0.01"])
    assert cfg.identifier.kind != "exact"
