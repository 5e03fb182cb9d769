"""How the solvers use ``torch.compile``: options, and skipping guards in steady state."""

from __future__ import annotations

import functools

import torch

from .console import quiet_inductor

COMPILE_OPTIONS = {
    "cpp.simdlen": 1,
    "cpp.vec_isa_ok": False,
    "cpp_wrapper": True,
    "cpp_wrapper_build_separate": True,
    "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.while_loop": torch.__version__},
}
"""Inductor options of ``compile`` and of :class:`~aci.multistep.MultiStep`, measured on a 2-core CPU:

- scalar C++ (``cpp.simdlen`` 1) for CPU kernels: the closed loop's innermost axes are tiny
  (n = 2, M <= 21), where masked vector loops lose; scalar kernels were 1.5x faster (five
  agents with 256 scenarios; 1000 agents) and compiled sooner. GPU (Triton) kernels ignore it.
- no probing of the CPU's vector instruction sets (``cpp.vec_isa_ok`` false): scalar kernels
  do not use them, and on a fresh cache the probe (a C++ compile per instruction set) made a
  process's first compile of even a one-line function take 13-20 s instead of 2-3 s.
- the C++ wrapper (``cpp_wrapper``): the code that allocates buffers and launches the kernels
  runs in C++ instead of Python; for one five-agent scenario, where that code is most of the
  cost, a compiled split step took 0.55-0.6 ms instead of 0.7 ms, and the multi-step loop runs
  its iterations in C++.
- the wrapper compiled apart from the kernels (``cpp_wrapper_build_separate``): g++ then builds
  the wrapper at ``-O1`` and only the kernels at ``-O3``. The wrapper of the main job's loop
  (~1,000 lines of buffer allocations and kernel calls) took 17.6-18.5 s to compile at ``-O3``
  with its kernel, and 1.6 s at ``-O1`` (its kernel apart: 1.9 s); the loop's first call fell from
  31-33 s to 17.6 s on an empty cache, at the same cost per step (68 vs 69 us) and the same
  numbers, bit for bit.
- the multi-step loop's graph in inductor's cache (``unsafe_marked_cacheable_functions``):
  inductor does not cache graphs with a ``while_loop`` unless told to, and the main job then
  compiled it again in every process (~20 s on a warm cache). Marking it is safe here: the
  cache key holds the loop's body and condition graphs whole, and the problem's tensors are
  inputs of the graph, not constants baked into it; the key carries the torch version.
"""


def compiled(fn):
    """``torch.compile`` as the solvers use it: static shapes, :data:`COMPILE_OPTIONS`.

    The wrapper is made at the first call: making it imports dynamo (~3 s), which a run whose
    compiled functions are never called (the multi-step path calls none) need not pay.
    """
    made = None

    @functools.wraps(fn)
    def call(*args, **kwargs):
        nonlocal made
        if made is None:
            quiet_inductor()
            made = torch.compile(fn, dynamic=False, options=dict(COMPILE_OPTIONS))
        return made(*args, **kwargs)

    return call


def steady_state():
    """A context that skips re-checking ``torch.compile``'s guards (only those that tell
    compiled versions apart still run).

    The solvers enter it only for inputs whose shape, dtype and device they have already
    integrated through the same compiled function, in a loop where nothing else changes: the
    guards would only confirm the version they already chose, at ~50 us a call.
    """
    return torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
