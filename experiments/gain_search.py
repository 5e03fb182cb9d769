"""Search per-agent settings of the five-agent example: many variants in one simulation.

Each variant is a disjoint copy of the five-agent network with its own per-agent settings, so
that V variants integrate as one network of 5 V agents (one compile, one vectorised right-hand
side). A copy whose states leave ``|x| < 100`` is marked diverged and parked at the origin with
zero weights each interval, so that it cannot poison the others (the copies are uncoupled).

Every variant starts from SPEC_BASE (below), whatever the config file says per agent.

    python experiments/gain_search.py --variants first --duration 20 \
        --set probe.amplitude=0.3 --set probe.off_after=10
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import numpy as np
import torch

from aci.config import apply_overrides, from_dict, load_raw
from aci.experiment import build, compile_choice
from aci.solver import Integrator


def _merge(a, b):
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


ACTIVE = (1, 3, 4, 5)
OWN_FIRST = [0.5, 1, 0, 0, 0, 0]
OWN_SECOND = [0, 0, 0, 0.5, 1, 0, 0, 0, 0, 0]
# docs/method.md#numerics's last five-agent setting, for every agent and in full, so that the variants
# below do not depend on what configs/five_agents.yaml currently holds: the paper's gains (agent
# 2 at eta_c = 2, eta_a = 5), gamma(0) = 100 I, no reset, lambda = 0, and the admissible initial
# weights (own-error block at the single-agent W*, the rest 0). Run with
# --set probe.amplitude=0.3 --set probe.off_after=10 (or 16) to reproduce the tables of docs/results/paper-gains.md.
SPEC_BASE = {
    i: {"critic": {"eta_c": c, "nu": nu, "initial_gain": 100.0, "reset_floor": 0.0,
                   "forgetting": 0.0, "initial_weights": w},
        "actor": {"eta_a": a, "eta_a1": 0.0, "initial_weights": w}}
    for i, (c, nu, a, w) in {1: (20.0, 5e-4, 0.1, OWN_FIRST), 2: (2.0, 5e-3, 5.0, [0.5, 1, 0]),
                             3: (20.0, 5e-3, 0.1, OWN_SECOND), 4: (20.0, 5e-3, 0.1, OWN_SECOND),
                             5: (10.0, 5e-4, 0.1, OWN_SECOND)}.items()
}  # agent 2 at the single-agent benchmark's eta_c = 2, eta_a = 5 (the search of its time, at 1e-3)

VARIANTS = {
    "default": {},
    "eta_c=2 (1,3,4,5)": {a: {"critic": {"eta_c": 2.0}} for a in ACTIVE},
    "eta_c=2, nu=0.005 (1,3,4,5)": {a: {"critic": {"eta_c": 2.0, "nu": 0.005}} for a in ACTIVE},
    "reset floor 1": {a: {"critic": {"reset_floor": 1.0}} for a in (1, 2, 3, 4, 5)},
    "reset floor 1, eta_c=2": {a: {"critic": {"reset_floor": 1.0, "eta_c": 2.0}} for a in ACTIVE},
    "gamma0=10, eta_c=2": {a: {"critic": {"initial_gain": 10.0, "eta_c": 2.0}} for a in ACTIVE},
    "eta_a=1 (1,3,4,5)": {a: {"actor": {"eta_a": 1.0}} for a in ACTIVE},
    "eta_a1=1 (Bhasin term)": {a: {"actor": {"eta_a1": 1.0}} for a in ACTIVE},
}


ALL = (1, 2, 3, 4, 5)
REFINED = {
    f"floor {f:g}, eta_c={c:g}{', gamma0=' + format(g, 'g') if g != 100 else ''}": {
        **{a: {"critic": {"reset_floor": f, "eta_c": c, "initial_gain": g}} for a in ACTIVE},
        2: {"critic": {"reset_floor": f, "initial_gain": g}}}
    for f, c, g in [(1, 2, 100), (10, 2, 100), (1, 0.5, 100), (10, 0.5, 100), (1, 5, 100),
                    (5, 2, 20), (1, 2, 20), (0.1, 2, 100)]
}

def _robust(floor=5.0, eta_c=2.0, gamma0=20.0, agents=ALL):
    return {a: {"critic": {"reset_floor": floor, "eta_c": eta_c, "initial_gain": gamma0}}
            for a in agents}


ONES = {"critic": {"initial_weights": 1.0}, "actor": {"initial_weights": 1.0}}
SINGLE_AGENT_GAIN = {"critic": {"initial_gain": 5000.0, "reset_floor": 50.0}}
FINAL = {
    "floor 5, eta_c=2, gamma0=20 (all)": _robust(),
    "same, agents 2, 5 from all ones": _merge(_robust(), {2: ONES, 5: ONES}),
    "same, agents 2, 5 ones, agent 2 gamma0=5000 floor 50": _merge(
        _robust(), {2: _merge(ONES, SINGLE_AGENT_GAIN), 5: ONES}),
    "same, agent 2 ones, gamma0=5000 floor 50": _merge(
        _robust(), {2: _merge(ONES, SINGLE_AGENT_GAIN)}),
    "floor 10, eta_c=2, gamma0=100, agents 2, 5 ones": _merge(
        _robust(10.0, 2.0, 100.0), {2: ONES, 5: ONES}),
    "floor 10, eta_c=2, gamma0=100": _robust(10.0, 2.0, 100.0),
    "floor 5, eta_c=2, gamma0=20 (1,3,4 only)": _robust(agents=(1, 3, 4)),
    "floor 5, eta_c=1, gamma0=20": _robust(5.0, 1.0, 20.0),
}
SETS = {"first": VARIANTS, "refined": REFINED, "final": FINAL}


def replicate(raw: dict, variants: dict) -> dict:
    """A config of len(variants) disjoint copies of the network in ``raw``."""
    A = np.asarray(raw["graph"]["adjacency"], dtype=float)
    pin = np.asarray(raw["graph"]["pinning"], dtype=float)
    n, V = len(pin), len(variants)
    big = copy.deepcopy(raw)
    big["graph"] = {"adjacency": np.kron(np.eye(V), A).tolist(), "pinning": np.tile(pin, V).tolist()}
    defaults = raw.get("agent_defaults", {})
    agents = {}
    for v, changes in enumerate(variants.values()):
        for i in range(1, n + 1):
            entry = _merge(defaults, raw["agents"][i])
            entry = _merge(entry, SPEC_BASE.get(i, {}) if n == 5 else {})
            entry = _merge(entry, changes.get(i, {}))
            if "Q_neighbours" in entry:
                entry["Q_neighbours"] = {int(j) + v * n: q for j, q in entry["Q_neighbours"].items()}
            agents[v * n + i] = entry
    big["agents"] = agents
    big.pop("agent_defaults", None)



    return big


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="configs/five_agents.yaml")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--set", dest="overrides", action="append", default=[])
    p.add_argument("--out", default="runs/gain_search")
    p.add_argument("--variants", choices=list(SETS), default="first")
    args = p.parse_args(argv)
    variants = SETS[args.variants]
    raw = apply_overrides(load_raw(args.config), args.overrides)
    raw["agents"] = {int(k): v for k, v in raw["agents"].items()}
    cfg = from_dict(replicate(raw, variants))
    ex = build(cfg)
    # Same probe phase in every copy: agent v*n + i must see agent i's shift.
    n = len(raw["graph"]["pinning"])
    ex.loop.probe.shifts.copy_(ex.loop.probe.shifts[:n].repeat(len(variants)))
    s = cfg.solver
    integ = Integrator(ex.loop, method=s.method, step_size=s.step_size,
                       compile=compile_choice(cfg)[0])
    lay = ex.loop.layout
    y = ex.initial_state
    V = len(variants)
    diverged_at = [None] * V
    interval = 0.1
    start = time.perf_counter()
    history = []
    with torch.no_grad():
        for k in range(round(args.duration / interval)):
            # the gain reset is the integrator's event, every critic.reset_every on the step grid
            y = integ(y, k * interval, (k + 1) * interval)
            parts = lay.unpack(y)
            x = parts["x"].reshape(1, V, n, -1)
            bad = (~torch.isfinite(x)).any(-1).any(-1) | (x.abs().amax(dim=(-1, -2)) > 100)
            for v in bad[0].nonzero()[:, 0].tolist():
                diverged_at[v] = diverged_at[v] or round((k + 1) * interval, 2)
            if any(d is not None for d in diverged_at):
                parked = torch.tensor([d is not None for d in diverged_at]).repeat_interleave(n)
                fresh = ex.loop.critic.initial_gain_matrix(1)
                for name, value in parts.items():
                    value[0, parked] = fresh[0, parked] if name == "critic_gain" else 0.0
                y = lay.pack(parts)
            history.append(torch.linalg.norm(lay.unpack(y)["x"][0], dim=-1).reshape(V, n).numpy())
    wall = time.perf_counter() - start
    final = history[-1]
    rows = ["| variant | diverged at (s) | final ‖x_i‖ (agents 1..5) | max ‖x_i‖ over the last 2 s |",
            "| --- | --- | --- | --- |"]
    last = np.max(np.stack(history[-20:]), axis=0)
    for v, name in enumerate(variants):
        rows.append(f"| {name} | {diverged_at[v] or '-'} | "
                    f"{', '.join(f'{a:.2g}' for a in final[v])} | {last[v].max():.2g} |")
    text = f"duration {args.duration:g} s, wall {wall:.0f} s, overrides {args.overrides}\n\n" + "\n".join(rows) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gain_search.md").write_text(text)
    (out / "gain_search.json").write_text(json.dumps({"variants": list(variants), "diverged_at": diverged_at,
                                                       "final": final.tolist()}, indent=2))
    print(text)


if __name__ == "__main__":
    main()
