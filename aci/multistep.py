"""The compiled many-step loop: :class:`MultiStep` traces one step and runs many as one call.

The step is traced with ``make_fx``, cleaned by graph passes (common subexpressions, identity
views, constants and subgraph reads lifted to inputs) and looped inside one compiled graph;
:class:`aci.solver.Integrator` uses it for ``split_rk4`` and ``rk4_fused`` between two events.
"""

from __future__ import annotations

import operator

import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.fx.experimental.proxy_tensor import make_fx
from torch.fx.experimental.symbolic_shapes import ShapeEnv
from torch.utils import _pytree as pytree

from .compiling import COMPILE_OPTIONS
from .console import quiet_inductor

POINTWISE_CAT_MAX = 2048
"""Carries of at most this many numbers compile ``cat`` and ``stack`` as masked reads
(inductor's ``force_pointwise_cat``) instead of inductor's CPU default, a buffer that each input
is written into through a view. A view is a tensor made and freed in every iteration, and a
small problem's step is mostly making and freeing tensors
(docs/results/performance.md#where-a-steps-time-goes): a five-agent step makes 0-4 views
instead of 62-106 and 22 or 16 fewer buffers, and runs 1.8x faster (carries of 615 and 1,015
numbers, ``benchmarks/pointwise_cat.py``). A large problem's step is its arithmetic, which the
masked reads slow: 2.4x at 1000 agents (carry 5e5). Values are selected, not computed
differently: the same numbers either way, bit for bit."""


class MultiStep:
    """``n`` steps of a step function as one compiled call: a ``while_loop`` around the step.

    ``step(t, h, carry) -> carry`` is one step of size ``h`` at time ``t`` (both 0-d tensors);
    ``carry`` a pytree of tensors (``None`` leaves allowed: they stay ``None``).
    ``self(k0, n_steps, h, carry)`` runs steps ``k = k0 .. k0 + n_steps - 1`` at ``t = k h``.
    ``k0``, ``n_steps`` and ``h`` enter the compiled loop as 0-d tensors, not as constants of
    its graph, so that one graph serves every interval, every start and every step size (no
    recompile: the startup layer's finer step runs through the main step's graph).
    The time is ``k.to(float64) * h``: the same IEEE product as :func:`~aci.split.as_time` of
    ``k * h``, and ``h`` a float64 tensor computes ``0.5 * h`` and ``h / 6`` as Python does, so
    the steps see the numbers the per-step loop gives them, and the results agree bit for bit
    (tests/test_multistep.py). For one five-agent scenario the per-call overhead of a compiled
    step is most of its cost; in one call it is paid once per interval
    (docs/results/performance.md#many-steps-per-compiled-call).

    The step is first traced to ATen operations (``make_fx`` on real tensors) and that graph is
    the loop's body: forward-mode AD (:mod:`aci.autodiff`) fails on fake tensors, as in dynamo
    (``aten._fw_primal`` asserts), and the traced graph has it expanded into plain tangent
    arithmetic. The loop around it (a ``while_loop``) is built as a graph (:func:`_loop_module`)
    and compiled by inductor directly, without dynamo. The problem's tensors that the step reads
    become inputs of the compiled loop (copied once, at the first call), so a problem that
    differs only in their values reuses the compiled loop from inductor's cache. The trace reads
    the problem once: like a compiled step, it is specific to the problem as it was at the first
    call, and it keeps no guards, so a problem changed afterwards (other than through the
    carried state) needs a new :class:`MultiStep`. It integrates without gradients
    (``torch.no_grad``): ``while_loop`` has no backward.
    """

    def __init__(self, step):
        self.step = step
        self._compiled: dict = {}  # carry structure, shapes, dtypes, devices -> compiled loop

    def __call__(self, k0: int, n_steps: int, h: float, carry):
        leaves, spec = pytree.tree_flatten(carry)
        present = tuple(i for i, x in enumerate(leaves) if x is not None)
        # while_loop needs the body's outputs to match its inputs in strides too: row-major
        # (a size-1 batch axis keeps a parent's stride otherwise)
        inputs = [dense(leaves[i]) for i in present]
        key = (spec, present, tuple((tuple(x.shape), x.dtype, x.device) for x in inputs))
        compiled_loop = self._compiled.get(key)
        if compiled_loop is None:
            compiled_loop = self._compiled[key] = self._build(spec, len(leaves), present, inputs)
        fn, constants, originals, versions = compiled_loop
        # A tensor the step reads that changed in place since it was traced (a link failure
        # rewrites the graph's buffers, aci.link_failures): its copy is refreshed, so the loop
        # reads current values. The version counters cost ~0.1 us each per call.
        for j, original in enumerate(originals):
            if original._version != versions[j]:
                constants[j].copy_(original)
                versions[j] = original._version
        device = inputs[0].device
        k0 = torch.full((), k0, dtype=torch.int64, device=device)
        n_steps = torch.full((), n_steps, dtype=torch.int64, device=device)
        h = torch.full((), h, dtype=torch.float64, device=device)
        out = fn(k0, n_steps, h, *inputs, *constants)[1:len(inputs) + 1]
        return pytree.tree_unflatten(_refill(len(leaves), present, out), spec)

    def _build(self, spec, n_leaves, present, inputs):
        step, dtype = self.step, inputs[0].dtype

        def flat_step(t, h, *xs):
            carry = pytree.tree_unflatten(_refill(n_leaves, present, xs), spec)
            out = pytree.tree_leaves(step(t, h, carry))
            # always copied: the strides a trace infers for an output may differ from the real
            # ones where an axis has size 1
            return tuple(out[i].clone(memory_format=torch.contiguous_format) for i in present)

        # real tensors: fake ones fail on forward-mode AD like dynamo does; make_fx still
        # refuses data-dependent control flow (reading a tensor's value on the host)
        device = inputs[0].device
        # distinct tensors: make_fx traces one object passed twice as one input (a leaf that
        # appears twice in the carry, likewise)
        t_like = torch.zeros((), dtype=dtype, device=device)
        h_like = torch.ones((), dtype=torch.float64, device=device)
        traced = [x.clone() if any(x is y for y in inputs[:i]) else x for i, x in enumerate(inputs)]
        with torch.no_grad():
            body_graph = make_fx(flat_step)(t_like, h_like, *traced)
        # make_dual's shape checks: results nobody reads
        body_graph.graph.eliminate_dead_code()
        constants, originals = _lift_constants(body_graph)
        # A fifth of the trace repeats itself (each evaluation recomputes the same products,
        # the tangents the primal's) and a tenth is views that change nothing: inductor drops
        # both only after tracing them again. After the lifting, where a tensor read twice
        # becomes one input and so what is made of it mergeable.
        drop_identity_views(body_graph.graph)
        merge_common_subexpressions(body_graph.graph)
        n_carry = len(traced)
        # Straight to inductor, without dynamo: no bytecode tracing of the body (~4 s, on a warm
        # cache too) and no cache lookup per call (~210 us; docs/results/performance.md#cold-start)
        loop_graph = _loop_module(body_graph, n_carry, len(constants), dtype)
        counts = [torch.zeros((), dtype=torch.int64, device=device) for _ in range(2)]
        # fake inputs, of a mode with a shape environment: while_loop's fake implementation needs
        # one, and inductor takes the mode of its inputs (static shapes all the same)
        fake_mode = FakeTensorMode(shape_env=ShapeEnv())
        example = [fake_mode.from_tensor(x, static_shapes=True)
                   for x in (*counts, h_like, *traced, *constants)]
        quiet_inductor()
        options = dict(COMPILE_OPTIONS)
        if sum(x.numel() for x in traced) <= POINTWISE_CAT_MAX:
            options["force_pointwise_cat"] = True
        fn = torch._inductor.compile(loop_graph, example, options=options)
        return fn, constants, originals, [x._version for x in originals]


def _loop_module(body_graph: torch.fx.GraphModule, n_carry: int, n_constants: int,
                 dtype: torch.dtype) -> torch.fx.GraphModule:
    """``(k0, n_steps, h, *carry, *constants) -> (k0 + n_steps, *carry after n_steps steps)``:
    a ``while_loop`` over ``body_graph`` (``(t, h, *carry, *constants) -> carry``), with
    ``t = (k.to(float64) * h).to(dtype)`` at step ``k``.

    The graph ``make_fx`` gives ``while_loop_op(cond, body, (k0, *carry), (k0 + n_steps, h,
    *constants))``, built without tracing: inductor traces it again anyway (functionalization),
    and a trace here would run the body's ~1,100 operations twice on fake tensors.
    """
    aten = torch.ops.aten

    def placeholders(graph, names):
        return [graph.placeholder(name) for name in names]

    # inside the loop: (k, *carry, end, h, *constants), as while_loop passes them
    names = ["k", *(f"carry_{i}" for i in range(n_carry)), "end", "h",
             *(f"constant_{i}" for i in range(n_constants))]
    cond = torch.fx.Graph()
    args = placeholders(cond, names)
    cond.output(cond.call_function(aten.lt.Tensor, (args[0], args[n_carry + 1])))

    body = torch.fx.Graph()
    args = placeholders(body, names)
    k, carry, h, consts = args[0], args[1:n_carry + 1], args[n_carry + 2], args[n_carry + 3:]
    t = body.call_function(aten._to_copy.default, (k,), {"dtype": torch.float64})
    t = body.call_function(aten.mul.Tensor, (t, h))
    if dtype != torch.float64:
        t = body.call_function(aten._to_copy.default, (t,), {"dtype": dtype})
    step_inputs = [n for n in body_graph.graph.nodes if n.op == "placeholder"]
    out = body.graph_copy(body_graph.graph, dict(zip(step_inputs, [t, h, *carry, *consts],
                                                     strict=True)))
    body.output((body.call_function(aten.add.Tensor, (k, 1)), *out))

    outer = torch.fx.Graph()
    k0, n_steps, h, *rest = placeholders(
        outer, ["k0", "n_steps", "h", *names[1:n_carry + 1], *names[n_carry + 3:]])
    carry, consts = rest[:n_carry], rest[n_carry:]
    end = outer.call_function(aten.add.Tensor, (k0, n_steps))
    loop = outer.call_function(torch.ops.higher_order.while_loop, (
        outer.get_attr("while_loop_cond_graph_0"), outer.get_attr("while_loop_body_graph_0"),
        (k0, *carry), (end, h, *consts)))
    outer.output(tuple(outer.call_function(operator.getitem, (loop, i))
                       for i in range(n_carry + 1)))
    root = torch.nn.Module()
    root.while_loop_cond_graph_0 = torch.fx.GraphModule(root, cond)
    # from body_graph: the subgraphs its nodes read (a torch.cond in the step, say); its tensors
    # are inputs already (_lift_constants)
    root.while_loop_body_graph_0 = torch.fx.GraphModule(body_graph, body)
    return torch.fx.GraphModule(root, outer)


def merge_common_subexpressions(graph: torch.fx.Graph) -> int:
    """Replace each pure ATen operation that repeats an earlier one (the same operation on the
    same nodes and the same constants) by that earlier one, in place; returns how many went.

    Pure: an ``OpOverload`` that draws no random numbers, in a graph where nothing mutates (a
    graph with an in-place operation is left as it is: two merged buffers would alias), so the
    merged graph computes every value it computed before, bit for bit. The graph's outputs and
    the arguments of its higher-order operators stay apart (:func:`_kept_apart`). Constants
    count as equal only if they are of one type and print the same (``0.0`` and ``-0.0``, ``1``
    and ``1.0`` or ``True`` stay apart); tensors only if they are one object.
    """
    if _mutates(graph):
        return 0
    calls = [n for n in graph.nodes if n.op == "call_function"]
    apart = _kept_apart(graph)
    seen: dict = {}
    merged = 0
    for node in calls:
        target = node.target
        if not isinstance(target, torch._ops.OpOverload) or node in apart \
                or torch.Tag.nondeterministic_seeded in target.tags:
            continue
        key = (target, _constant_key(node.args), _constant_key(node.kwargs))
        earlier = seen.setdefault(key, node)
        if earlier is not node:
            node.replace_all_uses_with(earlier)
            graph.erase_node(node)
            merged += 1
    return merged


def _mutates(graph: torch.fx.Graph) -> bool:
    """Whether any operation of ``graph`` is in place (its schema mutates an argument)."""
    return any(isinstance(n.target, torch._ops.OpOverload) and n.target._schema.is_mutable
               for n in graph.nodes if n.op == "call_function")


def _kept_apart(graph: torch.fx.Graph) -> set:
    """The nodes that must stay distinct values: the graph's outputs and the arguments of its
    higher-order operators (a ``cond``, an inner ``while_loop``). ``while_loop`` refuses a body
    whose outputs alias, or carries that alias; two such nodes made one would."""
    return {value for node in graph.nodes
            if node.op == "output" or (node.op == "call_function"
                                       and isinstance(node.target, torch._ops.HigherOrderOperator))
            for value in node.all_input_nodes}


_IDENTITY_CANDIDATES = frozenset({
    torch.ops.aten.alias.default, torch.ops.aten.expand.default, torch.ops.aten.view.default,
    torch.ops.aten._unsafe_view.default, torch.ops.aten.reshape.default,
    torch.ops.aten.permute.default, torch.ops.aten.slice.Tensor, torch.ops.aten.clone.default})


def drop_identity_views(graph: torch.fx.Graph) -> int:
    """Replace each view or copy of a node that is that node again (an ``expand`` to its own
    shape, an ``alias``, a full ``slice``: the same shape, strides, offset and dtype in the
    trace's ``meta["val"]``) by the node itself, in place; returns how many went.

    The values are the same, bit for bit; inductor drops such operations too, but only after
    tracing them again. What :func:`_kept_apart` names stays (the step's outputs are its own
    copies), and a graph with an in-place operation is left as it is (a copy dropped there would
    let it write into the original).
    """
    if _mutates(graph):
        return 0
    apart = _kept_apart(graph)
    dropped = 0
    for node in list(graph.nodes):
        if node.op != "call_function" or node.target not in _IDENTITY_CANDIDATES \
                or node in apart or not isinstance(node.args[0], torch.fx.Node):
            continue
        source = node.args[0]
        new, old = node.meta.get("val"), source.meta.get("val")
        if not isinstance(new, torch.Tensor) or not isinstance(old, torch.Tensor):
            continue
        if (new.shape, new.stride(), new.storage_offset(), new.dtype) == \
                (old.shape, old.stride(), old.storage_offset(), old.dtype):
            node.replace_all_uses_with(source)
            graph.erase_node(node)
            dropped += 1
    return dropped


def _constant_key(value):
    """A hashable key of an operation's arguments: nodes as themselves, containers by their
    items, tensors by identity, every other value by its type and its ``repr``."""
    if isinstance(value, torch.fx.Node):
        return value
    if isinstance(value, torch.Tensor):
        return ("tensor", id(value))
    if isinstance(value, (list, tuple)):
        return (type(value).__name__, tuple(_constant_key(v) for v in value))
    if isinstance(value, dict):
        return ("dict", tuple((k, _constant_key(v)) for k, v in value.items()))
    return (type(value).__name__, repr(value))


def _lift_constants(graph_module: torch.fx.GraphModule) -> tuple[list, list]:
    """Turn the tensor attributes that ``graph_module`` reads (``get_attr``), in its own graph or
    in the subgraphs of a ``cond`` or ``while_loop`` in it, into trailing inputs, one per tensor;
    returns their values, in input order: copies, so that no two alias (``while_loop`` refuses
    inputs that share storage), and the tensors they copy (whose version counters tell an
    in-place change)."""
    _hoist_subgraph_reads(graph_module)
    tensors = list(_tensor_reads(graph_module).values())
    _reads_to_inputs(graph_module, tensors, "constant")
    return [value.detach().clone() for value in tensors], tensors


_SUBGRAPH_OPERANDS = {
    torch.ops.higher_order.cond: ((1, 2), 3),  # (pred, true_fn, false_fn, operands)
    torch.ops.higher_order.while_loop: ((0, 1), 3),  # (cond_fn, body_fn, carried, additional)
}


def _hoist_subgraph_reads(graph_module: torch.fx.GraphModule) -> None:
    """Make the tensors that the subgraphs of ``graph_module``'s ``cond`` and ``while_loop``
    nodes read through ``get_attr`` extra operands of those nodes, read by ``graph_module``
    itself, and trailing inputs of every subgraph of the node (each takes all of them, so that
    their signatures still agree); nested subgraphs first."""
    graph = graph_module.graph
    for node in list(graph.nodes):
        spec = _SUBGRAPH_OPERANDS.get(node.target) if node.op == "call_function" else None
        if spec is None:
            continue
        positions, operands = spec
        subgraphs = [_attribute(graph_module, node.args[i].target) for i in positions]
        found: dict = {}
        for sub in subgraphs:
            _hoist_subgraph_reads(sub)
            found.update(_tensor_reads(sub))
        if not found:
            continue
        tensors = list(found.values())
        for sub in subgraphs:
            _reads_to_inputs(sub, tensors, "lifted")
        reads = []
        for value in tensors:
            name = next(f"_lifted_tensor_{i}" for i in range(len(graph.nodes) + 1)
                        if not hasattr(graph_module, f"_lifted_tensor_{i}"))
            graph_module.register_buffer(name, value, persistent=False)
            with graph.inserting_before(node):
                reads.append(graph.get_attr(name))
        args = list(node.args)
        args[operands] = (*args[operands], *reads)
        node.args = tuple(args)
    graph_module.recompile()


def _attribute(module: torch.nn.Module, target: str):
    for name in target.split("."):
        module = getattr(module, name)
    return module


def _tensor_reads(graph_module: torch.fx.GraphModule) -> dict:
    """The tensors ``graph_module``'s own graph reads through ``get_attr``: id -> tensor, in the
    order of their first read."""
    found: dict = {}
    for node in graph_module.graph.nodes:
        if node.op == "get_attr":
            value = _attribute(graph_module, node.target)
            if isinstance(value, torch.Tensor):
                found.setdefault(id(value), value)
    return found


def _reads_to_inputs(graph_module: torch.fx.GraphModule, tensors: list, prefix: str) -> None:
    """Replace ``graph_module``'s ``get_attr`` reads of ``tensors`` with new trailing inputs, one
    per tensor of ``tensors`` in order (read or not)."""
    graph = graph_module.graph
    placeholders = [n for n in graph.nodes if n.op == "placeholder"]
    anchor, inputs = (placeholders[-1] if placeholders else None), {}
    for j, value in enumerate(tensors):
        where = (graph.inserting_after(anchor) if anchor is not None
                 else graph.inserting_before(next(iter(graph.nodes))))
        with where:
            anchor = inputs[id(value)] = graph.placeholder(f"{prefix}_{j}")
    for node in list(graph.nodes):
        if node.op == "get_attr":
            placeholder = inputs.get(id(_attribute(graph_module, node.target)))
            if placeholder is not None:
                node.replace_all_uses_with(placeholder)
                graph.erase_node(node)
    graph_module.recompile()


def _refill(n_leaves: int, present, tensors) -> list:
    """The ``n_leaves`` leaves of a carry: ``tensors`` at the indices ``present``, else ``None``."""
    leaves = [None] * n_leaves
    for i, x in zip(present, tensors, strict=True):
        leaves[i] = x
    return leaves


def dense_tree(tree):
    """``tree`` with every tensor leaf row-major (:func:`dense`)."""
    return pytree.tree_map(lambda x: dense(x) if isinstance(x, torch.Tensor) else x, tree)


def dense(x: torch.Tensor) -> torch.Tensor:
    """``x`` with row-major strides (a copy only where it has others)."""
    strides, size = [], 1
    for n in reversed(x.shape):
        strides.append(size)
        size *= n
    if x.stride() == tuple(reversed(strides)):
        return x
    return x.clone(memory_format=torch.contiguous_format)
