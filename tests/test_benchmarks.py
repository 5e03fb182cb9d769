"""The benchmark scripts run (eager, tiny sizes; no timing is asserted) and skip cleanly."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aci.graph import Graph
from benchmarks import gpu_check
from benchmarks import run as bench
from benchmarks.networks import network_config, random_graph


@pytest.mark.parametrize("n", [1, 5, 200])
def test_random_graph_has_a_spanning_tree_and_bounded_in_degree(n):
    A, pin = random_graph(np.random.default_rng(n), n)
    g = Graph(A, pin)  # raises if an agent is unreachable from the leader
    assert g.unreachable_agents() == []
    assert (A > 0).sum(axis=1).max(initial=0) <= 2
    assert pin.sum() == 1.0


def test_network_config_builds_paper_agents_with_quadratic_bases():
    cfg = network_config(12, seed=4)
    assert cfg.n_agents == 12 and cfg.dynamics.kind == "paper"
    assert all(a.basis.kind == "quadratic" and a.basis.cross_terms for a in cfg.agents)


def test_gpu_check_skips_without_cuda(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert gpu_check.main([]) == 0
    assert "SKIP: no CUDA device" in capsys.readouterr().out


@pytest.mark.parametrize("perturbation, status", [(3e-7, 0), (3e-6, 1), (math.nan, 1)])
def test_gpu_check_dry_run_on_cpu(monkeypatch, capsys, perturbation, status):
    """The dry run (CPU against CPU) with the compared run's final state perturbed by a known
    relative amount: the script reports that amount and fails above its tolerance 1e-6.

    The entry perturbed is the largest (|y| >> 1), so the scale max(1, |y|) is exercised; the
    printed difference (3 digits) is the perturbation up to rounding of y + dy - y.
    """
    real_run, calls = gpu_check.run, []

    def run(device, **kwargs):
        y, wall, ex, integrator = real_run(device, **kwargs)
        calls.append(device)
        if len(calls) == 2:  # the compared device's single-scenario run
            k = int(y[0].abs().argmax())
            assert y[0, k].abs() > 10
            y = y.clone()
            y[0, k] += perturbation * y[0, k].abs()
        return y, wall, ex, integrator

    monkeypatch.setattr(gpu_check, "run", run)
    assert gpu_check.main(["--device", "cpu", "--horizon", "0.01", "--batch", "2", "--agents", "0",
                           "--extrapolation-batch", "0"]) == status
    out = capsys.readouterr().out
    assert calls == ["cpu"] * 4
    line = next(line for line in out.splitlines() if line.startswith("1. final state"))
    expected = "nan" if math.isnan(perturbation) else f"{perturbation:.2e}"
    assert f"max relative difference {expected} " in line, line
    assert line.endswith("pass" if status == 0 else "FAIL"), line
    assert ("FAILED: cpu and cpu results differ" in out) == (status == 1)


@pytest.mark.parametrize("perturbed", [None, "5.", "6."])
def test_gpu_check_dry_run_of_the_network_and_the_extrapolation_batch(monkeypatch, capsys, perturbed):
    """Checks 5 (a random network) and 6 (a batch of the extrapolation config), small, CPU
    against CPU: they pass, and each fails when its compared run's final state is moved by
    1e-5 relative (above the tolerance 1e-6)."""
    real, calls = gpu_check.run_config, []

    def run_config(cfg, **kwargs):
        y, wall, ex, integrator = real(cfg, **kwargs)
        calls.append((cfg.n_agents, kwargs["batch"]))
        check = "5." if cfg.n_agents == 20 else "6."
        if check == perturbed and len([c for c in calls if c == calls[-1]]) == 2:
            y = y * (1 + 1e-5) + 1e-5
        return y, wall, ex, integrator

    monkeypatch.setattr(gpu_check, "run_config", run_config)
    monkeypatch.setattr(gpu_check, "run", lambda device, **kw: real(
        gpu_check.load_config(gpu_check.CONFIG, [f"device={device}"]), **kw))
    status = gpu_check.main(["--device", "cpu", "--horizon", "0.01", "--batch", "2", "--agents", "20",
                             "--extrapolation-batch", "2"])
    out = capsys.readouterr().out
    assert calls == [(20, 1), (20, 1), (5, 2), (5, 2)]
    lines = {c: next(line for line in out.splitlines() if line.startswith(c)) for c in ("5.", "6.")}
    assert "5. 20 agents" in lines["5."] and "6. 2 scenarios" in lines["6."]
    for check, line in lines.items():
        assert ("FAIL" in line) == (check == perturbed), line
    assert status == (0 if perturbed is None else 1)


def test_benchmark_writes_its_tables(tmp_path):
    out = tmp_path / "results.md"
    bench.main(["--quick", "--no-compile", "--sections", "1,3,4", "--agents", "5",
                "--batches", "1,2", "--out", str(out)])
    text = out.read_text()
    for heading in ("## 1. Right-hand side", "## 3. Scaling in the number of agents",
                    "## 4. Scaling in the batch"):
        assert heading in text
    assert "NumPy baseline (Python loop over agents)" in text


@pytest.mark.slow
def test_benchmark_jax_section_runs(tmp_path):
    # Section 5 needs JAX and the compiled paths, which the quick test above leaves out; it broke
    # once when a private method it called was removed.
    pytest.importorskip("jax")
    out = tmp_path / "results.md"
    bench.main(["--quick", "--sections", "5", "--out", str(out)])
    text = out.read_text()
    assert "## 5. Against a JAX implementation" in text
    assert "| pass |" in text and "FAIL" not in text


@pytest.mark.slow
def test_the_staged_split_step_equals_the_split_step():
    # benchmarks/stage_loop.py measures the trade the performance page quotes; its staged loop
    # broke once unseen (a change to how MultiStep prepares a step's graph)
    from benchmarks import stage_loop

    loops, carry, h = stage_loop.split_loops()
    assert stage_loop.equal_after(loops, carry, h, n_steps=40)


def test_batch_layout_equations_are_acis_identifier():
    """benchmarks/batch_layout.py times hand-written copies of the identifier's equations; they
    must be aci's (relative 1e-12: rounding of sums in another order, outputs up to ~1e4)."""
    from benchmarks import batch_layout

    ident, inputs = batch_layout.problem(batch=7, n_agents=5, seed=1)
    assert batch_layout.largest_difference(ident, inputs) < 1e-12
    # and the check can fail: with another gain the hand-written V' is another one
    reference, _ = batch_layout.problem(batch=7, n_agents=5, seed=1)
    ident.gamma_vf.mul_(1.5)
    last = batch_layout.scenario_last(ident, *[batch_layout.scenarios_last(t) for t in inputs])
    ours = batch_layout.aci_derivatives(reference, *inputs)
    assert (batch_layout.scenarios_last(ours[3]) - last[3]).abs().max() > 1e-6


def test_the_threads_benchmark_times_a_setting_and_tabulates_ratios():
    from benchmarks.threads import measure_one, table

    r = measure_one(2, "eager", 1, rounds=1)
    assert r["torch_threads"] == 1 and r["per_step_s"] > 0 and r["method"] == "split_rk4"
    rows = table([{"n_agents": 5, "mode": "eager", "threads": t, "per_step_s": s}
                  for t, s in ((1, 0.004), (2, 0.006), (1, 0.002), (2, 0.002))], [1, 2])
    # the median of the repeats per thread count, and the ratio of 2 threads to 1
    assert rows.splitlines()[2] == "| 5 | eager | 3.00 | 4.00 | 1.33 |"


def test_large_networks_config_is_the_studied_network_and_method():
    """benchmarks/large_networks.py's network: 5% pinned, in-degree at most 3, the depth asked,
    the concurrent identifier, extrapolation's evaluation update (no gain in the state), the
    cooperative start, and an RK4 step where the start's fastest mode is stable."""
    import numpy as np

    from aci.config import from_dict
    from aci.experiment import build
    from aci.random_graphs import graph_depth
    from benchmarks.large_networks import FEEDBACK, config_dict, network, stable_step

    A, pinning = network(100)  # (at 40 agents the cooperative start leaves the actor's ball)
    assert pinning.sum() == 5 and (A > 0).sum(1).max() <= 3 and graph_depth(A, pinning) == 12
    cfg = from_dict(config_dict(100, duration=0.1))
    assert cfg.identifier.kind == "concurrent" and cfg.extrapolation.update == "evaluation"
    h = cfg.solver.step_size
    assert h == stable_step(A, pinning) and 0.1 / h == round(0.1 / h)
    lam = np.linalg.eigvals(np.diag(A.sum(1) + pinning) - A)
    assert h * 1.05 / (2 * lam.real.min()) * np.abs(lam).max() * FEEDBACK <= 1.5
    loop = build(cfg).loop
    assert not loop.carries_gain and loop.directional and loop.layout.size == 502 * 100
