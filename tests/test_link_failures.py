"""Link failures (aci.link_failures, docs/method.md#link-failures): the load-time checks, the
tables after a failure, the closed loop across a failure, and resume."""

from __future__ import annotations

import pytest
from conftest import ROOT

from aci.config import load_config
from aci.events import Event, Schedule
from aci.values import ConfigError

FIVE = str(ROOT / "configs" / "five_agents.yaml")
EXTRAPOLATION = str(ROOT / "configs" / "five_agents_extrapolation.yaml")


def failing(*failures, path=FIVE, extra=()):
    """The config of ``path`` with ``network.failures`` set to ``failures`` (YAML flow maps)."""
    return load_config(path, [f"network.failures=[{', '.join(failures)}]", *extra])


def messages(*failures, **kw):
    with pytest.raises(ConfigError) as info:
        failing(*failures, **kw)
    return info.value.messages


# ---------------------------------------------------------------------------- load-time checks
def test_a_valid_failure_loads():
    cfg = failing("{time: 10.0, receiver: 1, sender: 3}")
    assert cfg.network.failures == [{"time": 10.0, "receiver": 1, "sender": 3}]


def test_a_link_that_does_not_exist_names_what_the_receiver_hears():
    (msg,) = messages("{time: 1.0, receiver: 2, sender: 3}")
    assert "network.failures.1" in msg and "agent 2 does not hear agent 3" in msg
    assert "agent 2 hears no agent and the leader" in msg
    (msg,) = messages("{time: 1.0, receiver: 3, sender: 0}")
    assert "agent 3 does not hear the leader" in msg and "hears agents [1], not the leader" in msg


def test_a_link_that_failed_already():
    (msg,) = messages("{time: 1.0, receiver: 1, sender: 3}", "{time: 2.0, receiver: 1, sender: 3}")
    assert "network.failures.2" in msg and "has failed already" in msg


@pytest.mark.parametrize("time, expected", [
    (0.00025, "is not a whole number of steps of solver.step_size (0.0005 s"),
    (-1.0, "must be >= 0"),
    (31.0, "lies beyond solver.duration (30 s)"),
    ("soon", "must be a number of seconds"),
])
def test_bad_times(time, expected):
    (msg,) = messages(f"{{time: {time}, receiver: 1, sender: 3}}")
    assert "network.failures.1.time" in msg and expected in msg


@pytest.mark.parametrize("receiver, sender, expected", [
    (6, 3, "network.failures.1.receiver: must be an agent 1..5, got 6"),
    (0, 3, "network.failures.1.receiver: must be an agent 1..5, got 0"),
    (1, 7, "network.failures.1.sender: must be an agent 1..5 or 0 (the leader), got 7"),
    (1, 1, "network.failures.1.sender: agent 1 does not hear itself"),
])
def test_receiver_and_sender_out_of_range(receiver, sender, expected):
    (msg,) = messages(f"{{time: 1.0, receiver: {receiver}, sender: {sender}}}")
    assert expected in msg


def test_an_entry_that_is_not_a_failure():
    (msg,) = messages("{time: 1.0, receiver: 1}")
    assert "network.failures.1: expected {time: seconds, receiver: agent, sender: agent" in msg


def test_a_failure_that_cuts_agents_off_names_them_and_the_failure():
    (msg,) = messages("{time: 1.0, receiver: 5, sender: 2}")
    assert "agent 5 ceasing to hear agent 2 at 1 s leaves agent [5] without a path from the leader" in msg
    (msg,) = messages("{time: 2.0, receiver: 1, sender: 0}")
    assert "leaves agents [1, 3, 4] without a path from the leader" in msg


def test_the_cut_is_checked_after_every_failure_in_time_order():
    # Agent 1 stops hearing agent 3 at 1 s (fine), then the leader at 2 s: only the second cuts
    # agents 1, 3, 4 off; the error names it, and the first failure is not blamed.
    (msg,) = messages("{time: 2.0, receiver: 1, sender: 0}", "{time: 1.0, receiver: 1, sender: 3}")
    assert msg.startswith("network.failures.1: agent 1 ceasing to hear the leader at 2 s leaves agents")


def test_every_bad_failure_is_reported_in_one_pass():
    msgs = messages("{time: -1.0, receiver: 1, sender: 3}", "{time: 1.0, receiver: 2, sender: 4}",
                    "{time: 1.0, receiver: 9, sender: 3}")
    assert len(msgs) == 3
    assert sorted(m.split(":")[0].split(".")[2] for m in msgs) == ["1", "2", "3"]


# ---------------------------------------------------------------------------- one-shot events
def test_one_shot_event_times_are_due_once():
    ev = Event("x", (), lambda y, due, t: (y, None), at=(0.0, 0.003, 0.005))
    schedule = Schedule([ev], 1e-3)
    assert [k for k in range(10) if schedule.due(k)] == [0, 3, 5]
    assert schedule.next_after(0) == 3 and schedule.next_after(3) == 5
    assert schedule.next_after(5) is None
