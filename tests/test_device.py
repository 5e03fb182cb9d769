"""Device placement of the hot path, checked without a GPU on PyTorch's ``meta`` device.

Tensors on ``meta`` have shapes but no data: an operation mixing them with a tensor created on
the CPU by accident (``torch.tensor(...)`` without ``device=``) raises, and so does any read of a
value back to the host (``.item()``, ``bool(tensor)``), which on a GPU would be a
synchronisation. The right-hand side and an integration interval of the split integrator must
run there. (torchdiffeq's ``odeint`` checks its time grid on the host once per call, outside
the right-hand side; it is not covered.) ``benchmarks/gpu_check.py`` does the same check on a
real GPU with ``torch.cuda.set_sync_debug_mode("error")``.
"""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT

from aci.config import load_config
from aci.experiment import build
from aci.solver import Integrator
from benchmarks.networks import network_config


def _on_meta(ex):
    loop = ex.loop.to("meta")
    return loop, ex.initial_state.to("meta")


@pytest.mark.parametrize("identifier", ["dnn", "exact"])
def test_five_agent_hot_path_runs_on_meta(identifier):
    cfg = load_config(ROOT / "configs" / "five_agents.yaml",
                      ["solver.compile=false", f"identifier.kind={identifier}"])
    loop, y = _on_meta(build(cfg))
    t = torch.zeros((), dtype=y.dtype, device="meta")
    with torch.no_grad():
        f = loop(t, y)
        out = Integrator(loop, method="split_rk4", step_size=1e-3)(y, 0.0, 0.002)
    assert f.device.type == "meta" and f.shape == y.shape
    assert out.device.type == "meta" and out.shape == y.shape


def test_stacked_network_hot_path_runs_on_meta():
    loop, y = _on_meta(build(network_config(20, seed=2)))
    with torch.no_grad():
        out = Integrator(loop, method="split_rk4", step_size=1e-3)(y, 0.0, 0.001)
    assert out.device.type == "meta"


def test_built_experiment_lives_on_the_configured_device():
    cfg = load_config(ROOT / "configs" / "five_agents.yaml", ["device=meta"])
    ex = build(cfg)
    assert ex.initial_state.device.type == "meta"
    assert all(b.device.type == "meta" for b in ex.loop.buffers())
