"""Shared set-up: float64 everywhere, fixed seeds, one thread, and the paper's five-agent graph."""

from __future__ import annotations

import os
import random
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)

SEED = 20130413
ROOT = Path(__file__).resolve().parents[1]
"""The repository root (configs/ and benchmarks/ live there)."""
if str(ROOT) not in sys.path:  # benchmarks/ is imported by tests, whatever the working directory
    sys.path.insert(0, str(ROOT))

# The paper's five-agent network (docs/method.md#five-agent-network), 0-based: N_1={3}, N_2={}, N_3={1}, N_4={1},
# N_5={2} in the paper's numbering; all edge weights 1; a_10 = a_20 = 1.
FIVE_AGENT_ADJACENCY = np.array([
    [0, 0, 1, 0, 0],
    [0, 0, 0, 0, 0],
    [1, 0, 0, 0, 0],
    [1, 0, 0, 0, 0],
    [0, 1, 0, 0, 0],
], dtype=float)
FIVE_AGENT_PINNING = np.array([1, 1, 0, 0, 0], dtype=float)


@pytest.fixture(autouse=True)
def _seed_and_dtype():
    """Every test starts from the same seeds and in float64."""
    torch.set_default_dtype(torch.float64)
    torch.manual_seed(SEED)
    np.random.seed(SEED)
    random.seed(SEED)
    yield


@pytest.fixture
def rng():
    return np.random.default_rng(SEED)


@pytest.fixture
def five_agent_graph():
    from aci.graph import Graph

    return Graph(FIVE_AGENT_ADJACENCY, FIVE_AGENT_PINNING)


def perturbed_state(ex, scale=0.1, seed=1):
    """``ex``'s initial state moved off its symmetric values, so that no term vanishes; the
    critic's padding stays zero and gamma symmetric, as a real state has them."""
    gen = torch.Generator().manual_seed(seed)
    y = ex.initial_state
    parts = ex.loop.layout.unpack(y + scale * torch.randn(y.shape, generator=gen, dtype=y.dtype))
    mask = ex.loop.critic.mask
    parts["critic_weights"] = parts["critic_weights"] * mask
    parts["actor_weights"] = parts["actor_weights"] * mask
    gain = parts["critic_gain"]
    parts["critic_gain"] = 0.5 * (gain + gain.transpose(-1, -2)) * mask[..., None] * mask[..., None, :]
    return ex.loop.layout.pack(parts)


def pytest_configure(config):
    # torch's forward-mode AD loads its jvp decompositions through torch.jit.script once, which
    # warns about its own deprecation; that is torch-internal noise, not a finding of this suite.
    config.addinivalue_line(
        "filterwarnings", "ignore:`torch.jit.script` is deprecated:DeprecationWarning")


RK4_SETTINGS = {"solver": {"method": "rk4", "duration": 40.0, "startup_duration": 0.0,
                           "startup_substeps": 1},
                "probe": {"amplitude": 1.0, "off_after": 16.0, "shift": 0.0},
                "log": {"every": 1}}
"""What the inline configs of the unit tests were written for, where they set nothing else: plain
RK4 without a startup layer for 40 s, a probe of amplitude 1 until 16 s, unshifted, every record
logged. (The defaults are configs/five_agents.yaml's: split_rk4 with a startup layer, 30 s, a
probe of 0.3 until 10 s shifted by 1 s per agent, every third record.)"""


def rk4_settings(raw: dict) -> dict:
    """A copy of the raw config ``raw`` with :data:`RK4_SETTINGS` where it does not set them."""
    import copy

    out = copy.deepcopy(raw)
    for section, values in RK4_SETTINGS.items():
        node = out.get(section) or {}
        out[section] = {**values, **node}
    return out


def rk4_config(raw: dict):
    """``from_dict`` of ``raw`` with :data:`RK4_SETTINGS` where it does not set them."""
    from aci.config import from_dict

    return from_dict(rk4_settings(raw))
