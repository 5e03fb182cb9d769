"""Many steps per compiled call (aci.multistep.MultiStep): the same numbers as one call per step.

The multi-step path runs the steps between two events as one ``while_loop`` whose body is the
traced step, at the times ``k.to(float64) * h``: the same floating-point operations as the
per-step loop at ``as_time(k * h)``, so the comparisons here are exact (``torch.equal``).
"""

from __future__ import annotations

import pytest
import torch
from conftest import ROOT
from torch._dynamo.utils import counters

from aci import autodiff
from aci.compiling import compiled
from aci.config import load_config
from aci.experiment import build
from aci.multistep import MultiStep, drop_identity_views, merge_common_subexpressions
from aci.solver import Integrator, run_simulation
from aci.split import as_time

H = 1e-3


def _toy_step(t, h, carry):
    """A step that uses what the closed loop's step uses: forward-mode jacobians
    (aci.autodiff), the time, the step size, and a carry with a ``None`` leaf and a size-1
    batch axis."""
    y, aux = carry
    value, jac = autodiff.value_and_jacobian(torch.tanh, y)  # (1, 3), (1, 3, 3)
    rate = -value + torch.sin(t) * jac.sum(-1) + 0.1 * aux[0]
    return y + (0.5 * h) * rate + (h / 6.0) * rate, (rate, None)


def test_multistep_equals_the_step_by_step_loop_and_compiles_once():
    """Steps k0 .. k0 + n - 1 in one call equal the loop of the same compiled step called once
    per step bit for bit, for two interval lengths and starts and two step sizes, through one
    compiled graph (no recompile: the step size is an input). The reference is compiled too:
    eager ATen's vectorised tanh and sin differ from the compiled scalar ones in the last bit."""
    torch.manual_seed(0)
    y0 = torch.randn(1, 3, dtype=torch.float64)
    carry0 = (y0, (torch.zeros(1, 3, dtype=torch.float64), None))
    many = MultiStep(_toy_step)
    cases = ((0, 7, H), (7, 30, H), (3, 11, H / 16))
    counters.clear()
    with torch.no_grad():
        got = [many(k0, n, h, carry0) for k0, n, h in cases]
    inductor = counters["inductor"]
    assert len(many._compiled) == 1
    assert inductor["fxgraph_cache_miss"] + inductor["fxgraph_cache_hit"] == 1, dict(inductor)
    assert not counters["stats"]["unique_graphs"]  # no dynamo: the loop goes to inductor as traced
    step = compiled(_toy_step)
    for (k0, n, h), out in zip(cases, got, strict=True):
        carry = carry0
        with torch.no_grad():
            for k in range(k0, k0 + n):
                carry = step(as_time(k * h, like=y0), h, carry)
        assert out[1][1] is None
        assert torch.equal(out[0], carry[0]) and torch.equal(out[1][0], carry[1][0]), (k0, n, h)


def _compare(config, method, step_size, duration, overrides=()):
    """Final states of ``duration`` seconds through the compiled per-step path (``False``) and
    the multi-step path (``True``), each checked to have taken its path."""
    ex = build(load_config(str(ROOT / "configs" / config),
                           ["solver.startup_duration=0", *overrides]))
    finals = {}
    for multistep in (False, True):
        integ = Integrator(ex.loop, method=method, step_size=step_size, compile=True,
                           multistep=multistep)
        with torch.no_grad():
            result = run_simulation(ex.loop, ex.initial_state, duration=duration,
                                    record_every=0.01, chunk=duration, integrator=integ)
        finals[multistep] = result.states[-1]
        assert bool(multistep) == bool(integ._multistep and integ._multistep._compiled)
    return finals


@pytest.mark.slow
def test_five_agents_split_rk4_multistep_equals_per_step():
    """0.1 s of configs/five_agents.yaml (split_rk4, 5e-4, 200 steps) with the gain reset every
    3.5 ms (7 steps: the events fall inside the record intervals, which the multi-step path
    ends at): the multi-step path equals the per-step compiled path bit for bit. That the
    resets act is checked eagerly: without them the final gain differs."""
    every = ["agent_defaults.critic.reset_every=0.0035"]
    finals = _compare("five_agents.yaml", "split_rk4", 5e-4, 0.1, every)
    assert torch.equal(finals[True], finals[False])
    eager = {}
    for name, overrides in (("reset", every), ("none", ["agent_defaults.critic.reset_every=1"])):
        ex = build(load_config(str(ROOT / "configs" / "five_agents.yaml"),
                               ["solver.startup_duration=0", "solver.compile=false", *overrides]))
        with torch.no_grad():
            eager[name] = run_simulation(ex.loop, ex.initial_state, duration=0.1,
                                         method="split_rk4", step_size=5e-4).states[-1]
    gain = ex.loop.layout.slices["critic_gain"]
    assert not torch.equal(eager["reset"][:, gain], eager["none"][:, gain])
    assert torch.allclose(eager["reset"], finals[True], rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_five_agents_extrapolation_rk4_fused_multistep_equals_per_step():
    """0.1 s of configs/five_agents_extrapolation.yaml (rk4_fused, 1e-3) with the points
    redrawn every 35 ms (an event that changes the rates, inside the record intervals): the
    multi-step path equals the per-step compiled path bit for bit."""
    finals = _compare("five_agents_extrapolation.yaml", "rk4_fused", 1e-3, 0.1,
                      ["extrapolation.redraw_every=0.035"])
    assert torch.equal(finals[True], finals[False])


@pytest.mark.slow
def test_startup_layer_runs_through_the_main_steps_graph():
    """The startup layer (0.02 s at a quarter of the step) runs through the main step's
    compiled loop, the step size being one of its inputs: 0.04 s of layered run compile one
    graph (nothing else runs compiled: the start evaluation and the gain reset are eager), and
    its first 0.02 s equal the per-step compiled path at the fine step bit for bit."""
    ex = build(load_config(str(ROOT / "configs" / "five_agents.yaml"), ["solver.startup_duration=0"]))
    integ = Integrator(ex.loop, method="split_rk4", step_size=5e-4, compile=True)
    counters.clear()
    with torch.no_grad():
        layered = run_simulation(ex.loop, ex.initial_state, duration=0.04, record_every=0.01,
                                 chunk=0.04, integrator=integ, startup_duration=0.02,
                                 startup_substeps=4)
    inductor = counters["inductor"]
    assert inductor["fxgraph_cache_miss"] + inductor["fxgraph_cache_hit"] == 1, dict(inductor)
    fine = Integrator(ex.loop, method="split_rk4", step_size=1.25e-4, compile=True,
                      multistep=False)
    with torch.no_grad():
        reference = run_simulation(ex.loop, ex.initial_state, duration=0.02, record_every=0.01,
                                   chunk=0.02, integrator=fine)
    assert not fine._multistep
    assert torch.equal(layered.states[2], reference.states[-1])
    assert not torch.equal(layered.states[4], layered.states[2])


def test_a_problem_with_other_tensors_reuses_the_cached_loop_with_its_own_values():
    """The problem's tensors are inputs of the compiled loop, not constants of it: a second
    problem that differs only in a tensor's values finds the first one's loop in inductor's
    cache (no second compile) and still integrates with its own values."""
    y0 = torch.linspace(-1.0, 1.0, 3, dtype=torch.float64)[None]

    def toy(scale):
        def step(t, h, carry):
            (y,) = carry
            return (y + h * (-scale * y + torch.sin(t)),)
        return step

    scales = [torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64) * c for c in (1.0, 3.0)]
    counters.clear()
    with torch.no_grad():
        got = [MultiStep(toy(scale))(0, 50, H, (y0,))[0] for scale in scales]
    inductor = counters["inductor"]
    assert inductor["fxgraph_cache_miss"] + inductor["fxgraph_cache_hit"] == 2, dict(inductor)
    assert inductor["fxgraph_cache_hit"] >= 1, dict(inductor)
    assert not torch.equal(got[0], got[1])
    for scale, out in zip(scales, got, strict=True):
        step, carry = compiled(toy(scale)), (y0,)
        with torch.no_grad():
            for k in range(50):
                carry = step(as_time(k * H, like=y0), H, carry)
        assert torch.equal(out, carry[0])


def test_a_step_with_a_subgraph_in_its_trace_runs_in_the_loop():
    """A step whose trace holds a subgraph (a ``cond``, read through ``get_attr``) keeps it in
    the loop's body, and a problem tensor read inside a branch is an input like the others: the
    loop takes both branches as the Python ``if`` of an eager loop does, bit for bit (additions
    and multiplications only, so eager and compiled round alike)."""
    from torch._higher_order_ops.cond import cond_op

    offset = torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)

    def shrink(y):
        return (y * 0.5 - offset,)

    def grow(y):
        return (y + 1.0,)

    def step(t, h, carry):
        (y,) = carry
        (z,) = cond_op(y[0, 0] > 0, shrink, grow, (y,))
        return (z + h * y,)

    y0 = torch.tensor([[0.4, -0.2, 0.1]], dtype=torch.float64)
    with torch.no_grad():
        (got,) = MultiStep(step)(0, 40, H, (y0,))
    y, signs = y0, set()
    for _ in range(40):
        signs.add(bool(y[0, 0] > 0))
        (z,) = shrink(y) if y[0, 0] > 0 else grow(y)
        y = z + H * y
    assert signs == {True, False}
    assert torch.equal(got, y)


def _calls(graph_module):
    return [n for n in graph_module.graph.nodes if n.op == "call_function"]


def test_merging_common_subexpressions_keeps_every_value_bit_for_bit():
    """Repeated pure operations go, each value stays: the merged graph gives the traced
    function's outputs exactly; constants that compare equal in Python but differ as floats
    (0.0 and -0.0: ``x * 0.0`` is -0.0 where x < 0) stay apart, and random draws stay two."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def f(x):
        a = torch.sin(x) * torch.cos(x)
        b = torch.sin(x) * torch.cos(x)  # the same three operations again
        signed = x * 0.0, x * -0.0  # not the same constant
        noise = torch.rand_like(x), torch.rand_like(x)  # never merged
        return a + b, *signed, noise[0] - noise[1], x.clone(), x.clone()  # outputs stay apart

    x = torch.tensor([-1.5, 0.25, 2.0], dtype=torch.float64)
    graph_module = make_fx(f)(x)
    before = len(_calls(graph_module))
    assert merge_common_subexpressions(graph_module.graph) == 3
    graph_module.recompile()
    assert len(_calls(graph_module)) == before - 3
    outputs = next(n for n in graph_module.graph.nodes if n.op == "output").args[0]
    assert outputs[-1] is not outputs[-2]
    total, zero, negative_zero, noise, _, _ = graph_module(x)
    expected = f(x)
    assert torch.equal(total, expected[0])
    assert torch.equal(torch.signbit(zero), torch.signbit(expected[1]))
    assert torch.equal(torch.signbit(negative_zero), torch.signbit(expected[2]))
    assert not torch.equal(torch.signbit(zero), torch.signbit(negative_zero))
    assert bool((noise != 0).all())  # two draws, not one subtracted from itself


def test_a_graph_that_mutates_is_not_merged():
    """Two equal ``zeros`` merged would be one buffer, and an in-place add on one would show in
    the other; a copy dropped would let an in-place add write into its original: a graph with
    any in-place operation is left as it is."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def f(x):
        a, b = torch.zeros(3, dtype=x.dtype), torch.zeros(3, dtype=x.dtype)
        a.add_(x)
        c = b.clone()
        c.add_(x)
        return a, b, c

    graph_module = make_fx(f)(torch.ones(3, dtype=torch.float64))
    before = len(_calls(graph_module))
    assert merge_common_subexpressions(graph_module.graph) == 0
    assert drop_identity_views(graph_module.graph) == 0
    assert len(_calls(graph_module)) == before
    graph_module.recompile()
    a, b, c = graph_module(torch.ones(3, dtype=torch.float64))
    assert torch.equal(b, torch.zeros(3, dtype=torch.float64))


def test_identity_views_go_and_real_ones_stay():
    """An ``expand`` to its own shape, a full slice, a ``view`` to the same shape, an ``alias``
    and a ``clone`` inside the graph are their input again and go; an ``expand`` that broadcasts
    and a slice that cuts stay, and so does the copy that is an output; the values are the
    same, bit for bit."""
    from torch.fx.experimental.proxy_tensor import make_fx

    def f(x):
        same = x.expand(2, 3)[:, 0:3].view(2, 3).clone() * torch.ops.aten.alias(x)
        wider = x[None].expand(4, 2, 3).sum(0)
        cut = x[:, 1:]
        return same + wider, cut.sum(), x.clone()

    x = torch.arange(6, dtype=torch.float64).reshape(2, 3) / 7
    graph_module = make_fx(f)(x)
    targets = [n.target for n in _calls(graph_module)]
    assert drop_identity_views(graph_module.graph) == 5
    graph_module.recompile()
    kept = [n.target for n in _calls(graph_module)]
    aten = torch.ops.aten
    assert kept.count(aten.expand.default) == targets.count(aten.expand.default) - 1 == 1
    assert kept.count(aten.slice.Tensor) == 1  # the cut
    assert kept.count(aten.clone.default) == 1  # the output's
    assert aten.alias.default not in kept and aten.view.default not in kept
    for got, expected in zip(graph_module(x), f(x), strict=True):
        assert torch.equal(got, expected)


def test_the_inputs_of_a_loop_inside_the_step_stay_apart():
    """Two equal expressions that enter a ``while_loop`` inside the step (two zero carries) are
    not merged into one: the inner loop refuses carries that alias. The loop runs, bit for bit
    the eager loop."""
    from torch._higher_order_ops.while_loop import while_loop_op

    def cond(i, a, b, y):
        return i < 3

    def body(i, a, b, y):
        return i + 1, a + y, b - 0.5 * y

    def step(t, h, carry):
        (y,) = carry
        start = (torch.zeros((), dtype=torch.int64), torch.zeros_like(y), torch.zeros_like(y))
        _, a, b = while_loop_op(cond, body, start, (y,))
        return (y + h * (a * b),)

    y0 = torch.tensor([[0.4, -0.2, 0.1]], dtype=torch.float64)
    with torch.no_grad():
        (got,) = MultiStep(step)(0, 5, H, (y0,))
    y = y0
    for _ in range(5):
        a, b = torch.zeros_like(y), torch.zeros_like(y)
        for _ in range(3):
            a, b = a + y, b - 0.5 * y
        y = y + H * (a * b)
    assert torch.equal(got, y)


@pytest.mark.parametrize("limit, masked", [(None, True), (0, False)])
def test_small_carries_compile_cat_as_masked_reads(monkeypatch, limit, masked):
    """A carry of at most ``POINTWISE_CAT_MAX`` numbers is compiled with inductor's
    ``force_pointwise_cat`` (masked reads, no view per input of a ``cat``); a larger one with
    inductor's defaults. The options are caught at the compile, which is not run."""
    import aci.multistep as multistep

    if limit is not None:
        monkeypatch.setattr(multistep, "POINTWISE_CAT_MAX", limit)
    seen = {}

    class Caught(Exception):
        pass

    def catch(graph, example, options):
        seen.update(options)
        raise Caught

    monkeypatch.setattr(torch._inductor, "compile", catch)
    carry = (torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64),
             (torch.zeros(1, 3, dtype=torch.float64), None))
    with torch.no_grad(), pytest.raises(Caught):
        MultiStep(_toy_step)(0, 3, H, carry)
    assert seen.get("force_pointwise_cat", False) is masked
    assert seen["cpp_wrapper"] is True  # aci's other options kept
