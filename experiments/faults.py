"""Communication faults on the five-agent network and on random graphs: what survives, what degrades.

Usage::

    # the tables: every (method, fault) row, 21 starts, 30 s (each row one batch)
    python experiments/faults.py --out runs/faults
    python experiments/faults.py --out runs/faults --methods seed --faults none loss   # some rows
    python experiments/faults.py --out runs/faults --report          # only tabulate the rows in OUT
    # the largest loss / delay that a method survives, by bisection (every probe logged)
    python experiments/faults.py --out runs/faults --bisect loss --methods extrapolation
    python experiments/faults.py --out runs/faults --bisect delay --methods seed
    # random graphs under 20% loss and a 50 ms delay together (10 ms period)
    python experiments/faults.py --out runs/faults --graphs 20 --starts 1

Methods (``--methods``):

- ``extrapolation``: configs/five_agents_extrapolation.yaml (Bellman-error extrapolation, the
  true drift, no probe);
- ``seed``: configs/five_agents.yaml (the paper's method: DNN identifier, probe, split_rk4 at 5e-4).

Starts: the configured one plus 20 uniform in ``[-3, 3]^2`` per agent (``scenarios.count=21``,
``scenarios.initial_state=uniform``, ``scenarios.spread=3``, ``scenarios.seed=1``: the starts of
docs/results/extrapolation.md), 30 s. Faults (``--faults``, the ``network`` section of the config):

- ``none``: ideal channels;
- ``loss``: a message every 10 ms on every edge, each lost with probability 0.2;
- ``delay``: a message every 10 ms, delivered 50 ms (5 periods) late per hop;
- ``failure``: agent 1 stops hearing agent 3 at 10 s (ideal channels otherwise);
- ``combined``: all three together.

Per row (``OUT/rows/<method>__<fault>.json``; ``OUT/table.md`` and ``OUT/results.json`` gather
every row in OUT): consensus (every ``||x_i(T)|| < 0.01``, never diverged), lasting consensus
(``max_i ||x_i(t)|| < 0.01`` at every record with ``t`` in ``[--window, T]``), divergence, the
median time to consensus (the first record after which ``max_i ||x_i||`` stays below 0.01), the
mean cost per agent over the starts that did not diverge, agent 2's ``max |Wc - W*|`` over those
(``W* = [0.5, 1, 0]``), the wall time, and the change against the method's fault-free row.
Survival: the extrapolation method needs consensus from at least 19 of 21 starts and none
diverged; the seed's method (14 of 21 without faults) survives a fault where it loses at most 2
starts of its fault-free count.

Bisection (``--bisect loss|delay``): the largest loss (to 2.5 percentage points, in
``[0, 1)``) and the largest delay (to one 10 ms period; an upper bracket found by doubling) that
a method survives by the criterion above, assuming survival is monotone in the fault. Every probe
is a full 21-start row, logged with its value and counts to ``OUT/bisect_<fault>_<method>.json``.

Random graphs (``--graphs G``): the ``G`` cheapest of experiments/random_graphs.py's graphs 0-49
by ``P N M^1.5`` (its ordering; ``M`` the largest basis, ``P`` the points), with its recommended
settings (extended support, ``P = max(150, ceil(1.5 M))`` points, RK4 at 0.01 s) except the
stability gate, which a message period refuses (it linearises the whole network from weights no
agent holds), and a 10 ms period, 20% loss and a 50 ms delay; ``--starts`` starts per graph,
``--graph-duration`` s, lasting consensus over ``[--graph-window, T]``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from _common import CONSENSUS_TOL, W_STAR, time_to_consensus  # noqa: E402
from random_graphs import config_dict, features, final_max_real_part, graph_of  # noqa: E402

from aci.api import run  # noqa: E402
from aci.config import from_dict, load_config  # noqa: E402
from aci.graph import Graph  # noqa: E402
from aci.trajectory import Trajectory  # noqa: E402

METHODS = {"extrapolation": "configs/five_agents_extrapolation.yaml", "seed": "configs/five_agents.yaml"}
PERIOD = 0.01
# eager: on main fe4e0ab the compiled integration does not apply a failure's new graph tables to
# the plant (the recorded quantities do): the five-agent extrapolation config with this failure
# compiled reaches consensus from 0 of 21 starts, the plant's x_1' at 20 s fits epoch 0's error
# 2 x_1 - x_3, not the recorded input; eager, scenario 0 converges (docs/results/faults.md)
FAILURE = ["network.failures=[{time: 10.0, receiver: 1, sender: 3}]", "solver.compile=false"]
FAULTS = {
    "none": [],
    "loss": [f"network.period={PERIOD}", "network.loss=0.2"],
    "delay": [f"network.period={PERIOD}", "network.delay=0.05"],
    "failure": FAILURE,
    "combined": [f"network.period={PERIOD}", "network.loss=0.2", "network.delay=0.05", *FAILURE],
}
FAULT_NAMES = {"none": "none (ideal channels)", "loss": "20% loss, 10 ms period",
               "delay": "50 ms delay, 10 ms period", "failure": "agent 1 stops hearing agent 3 at 10 s",
               "combined": "all three"}
STARTS = ["scenarios.count=21", "scenarios.initial_state=uniform", "scenarios.spread=3", "scenarios.seed=1"]
EXTRAPOLATION_NEEDS = 19  # of 21, none diverged
SEED_MAY_LOSE = 2         # starts of its fault-free count


# ---------------------------------------------------------------- one row: a (method, fault) batch

def evaluate(method: str, label: str, overrides: list[str], args) -> dict:
    """Run ``method`` under ``overrides`` as one batch and measure it (module docstring)."""
    row_path = args.out / "rows" / f"{method}__{label}.json"
    if row_path.exists() and not args.redo:
        return json.loads(row_path.read_text())
    sets = [*STARTS, f"solver.duration={args.duration}", "log.tensorboard=false", *overrides, *args.set]
    cfg = load_config(ROOT / METHODS[method], sets)
    require_fault_model(cfg)
    out = args.out / "runs" / f"{method}__{label}"
    start = time.perf_counter()
    summary = run(cfg, out, quiet=True, figures=False, overwrite=True).summary
    wall = time.perf_counter() - start
    traj = Trajectory.load(out / "trajectory.npz")
    per = summary["scenarios"]["per_scenario"]
    ok = np.array([not s["diverged"] for s in per])
    consensus = np.array([bool(s["consensus"]) for s in per])
    worst = np.linalg.norm(traj.x, axis=-1).max(axis=-1)  # (T, B)
    window = traj.times >= args.window - 1e-9
    lasting = ok & (worst[window] < CONSENSUS_TOL).all(axis=0)
    ttc = time_to_consensus(traj)
    final = traj.critic_weights[-1]  # (B, N, M)
    agent2 = np.abs(final[:, 1, :3] - W_STAR).max(axis=1)  # (B,)
    row = {"method": method, "fault": label, "overrides": sets, "count": len(per),
           "consensus": int(consensus.sum()), "lasting": int(lasting.sum()), "diverged": int((~ok).sum()),
           "median_time_to_consensus": float(np.median(ttc[consensus])) if consensus.any() else None,
           "mean_cost": traj.cost[-1][ok].mean(axis=0).tolist() if ok.any() else None,
           "agent2_max_error": float(agent2[ok].max()) if ok.any() else None,
           "agent2_median_error": float(np.median(agent2[ok])) if ok.any() else None,
           "wall_s": wall, "run_dir": str(out),
           "per_start": [{"start": b, "consensus": bool(consensus[b]), "lasting": bool(lasting[b]),
                          "diverged": bool(not ok[b]), "time_to_consensus": float(ttc[b]),
                          "max_norm_window": float(worst[window, b].max()),
                          "agent2_error": float(agent2[b])} for b in range(len(per))],
           "network": summary.get("network")}
    row_path.parent.mkdir(parents=True, exist_ok=True)
    row_path.write_text(json.dumps(row, indent=1))
    if not args.keep_trajectories:
        (out / "trajectory.npz").unlink(missing_ok=True)
    return row


def require_fault_model(cfg) -> None:
    """Refuse a faulty config on a checkout whose run path does not read ``network`` yet (it would
    silently run ideal channels)."""
    import importlib.util
    if cfg.network.period is not None and importlib.util.find_spec("aci.channels") is None:
        raise SystemExit("this checkout has no aci.channels: network.period/loss/delay would be ignored")
    if cfg.network.failures and importlib.util.find_spec("aci.link_failures") is None:
        raise SystemExit("this checkout has no aci.link_failures: network.failures would be ignored")


def survives(row: dict, baseline: dict | None) -> bool:
    """The issue's survival criterion for the row's method (module docstring)."""
    if row["method"] == "extrapolation":
        return row["consensus"] >= EXTRAPOLATION_NEEDS and row["diverged"] == 0
    return baseline is not None and row["consensus"] >= baseline["consensus"] - SEED_MAY_LOSE


def rows_in(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "rows").glob("*.json"))]


def _f(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def delivered(row: dict) -> str:
    """The delivered fraction of the messages, the batch's mean over edges and its worst edge
    (summary.json's ``network``), "-" without messages."""
    batch = ((row.get("network") or {}).get("batch") or {}).get("delivered_fraction")
    if not batch:
        return "-"
    means = [e["mean"] for e in batch.values()]
    return f"{np.mean(means):.3f}, {min(e['min'] for e in batch.values()):.3f}"


def table(rows: list[dict]) -> str:
    """The fault rows of every method, in FAULTS order, then the bisection probes."""
    base = {r["method"]: r for r in rows if r["fault"] == "none"}
    order = {name: k for k, name in enumerate(FAULTS)}
    named = sorted((r for r in rows if r["fault"] in FAULTS),
                   key=lambda r: (list(METHODS).index(r["method"]), order[r["fault"]]))
    lines = ["| method | fault | consensus | lasting (20-30 s) | diverged | survives | vs fault-free "
             "| median t_c (s) | mean cost per agent (1..5) | agent 2 max abs(Wc - W*) (median) "
             "| delivered (mean, min over edges) | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in named:
        b = base.get(r["method"])
        n = r["count"]
        if b is None or r is b:
            delta = "-"
        else:
            dc = r["consensus"] - b["consensus"]
            dt = (None if r["median_time_to_consensus"] is None or b["median_time_to_consensus"] is None
                  else r["median_time_to_consensus"] - b["median_time_to_consensus"])
            cost = (None if r["mean_cost"] is None or b["mean_cost"] is None
                    else 100 * (sum(r["mean_cost"]) / sum(b["mean_cost"]) - 1))
            delta = f"{dc:+d} starts, t_c {_f(dt, '+.1f')} s, cost {_f(cost, '+.1f')}%"
        cost = "-" if r["mean_cost"] is None else ", ".join(f"{c:.2f}" for c in r["mean_cost"])
        lines.append(
            f"| {r['method']} | {FAULT_NAMES[r['fault']]} | {r['consensus']}/{n} | {r['lasting']}/{n} "
            f"| {r['diverged']}/{n} | {'yes' if survives(r, b) else 'no'} | {delta} "
            f"| {_f(r['median_time_to_consensus'], '.1f')} | {cost} "
            f"| {_f(r['agent2_max_error'], '.2e')} ({_f(r['agent2_median_error'], '.1e')}) | {delivered(r)} "
            f"| {r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


def write_tables(out: Path) -> str:
    rows = rows_in(out)
    text = "## Fault rows\n\n" + table(rows)
    for path in sorted(out.glob("bisect_*.json")):
        text += "\n" + bisect_table(json.loads(path.read_text()))
    graphs = out / "graphs" / "results.json"
    if graphs.exists():
        text += "\n" + graphs_table(json.loads(graphs.read_text()))
    gauges = [json.loads(p.read_text()) for p in sorted((out / "gauge").glob("*.json"))]
    gauges.sort(key=lambda g: list(FAULTS).index(g["fault"]))
    text += "\n" + gauge_table(gauges)
    (out / "table.md").write_text(text)
    results = {"rows": rows, "bisections": [json.loads(p.read_text()) for p in sorted(out.glob("bisect_*.json"))],
               "graphs": json.loads(graphs.read_text()) if graphs.exists() else None, "gauge": gauges}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    return text


# ---------------------------------------------------------------- bisection

def fault_overrides(kind: str, value: float) -> tuple[str, list[str]]:
    """The label and overrides of a loss probability or a delay in seconds (10 ms period)."""
    if kind == "loss":
        if abs(value - 0.2) < 1e-12:  # the table's row
            return "loss", FAULTS["loss"]
        return f"loss={value:.4f}", [f"network.period={PERIOD}", f"network.loss={value:.4f}"]
    periods = round(value / PERIOD)
    if periods == 5:
        return "delay", FAULTS["delay"]
    return f"delay={periods:03d}periods", [f"network.period={PERIOD}", f"network.delay={periods * PERIOD:.2f}"]


def bisect(kind: str, method: str, args) -> dict:
    """The largest ``kind`` value the method survives, every probe logged (module docstring)."""
    log_path = args.out / f"bisect_{kind}_{method}.json"
    baseline = evaluate(method, "none", FAULTS["none"], args)
    probes = []

    def probe(value: float) -> bool:
        label, sets = fault_overrides(kind, value)
        row = evaluate(method, label, sets, args)
        ok = survives(row, baseline)
        probes.append({"value": value, "consensus": row["consensus"], "lasting": row["lasting"],
                       "diverged": row["diverged"], "count": row["count"], "survives": ok,
                       "wall_s": row["wall_s"]})
        print(f"bisect {kind} {method}: {value:g} -> consensus {row['consensus']}/{row['count']}, "
              f"diverged {row['diverged']}, survives {ok}", flush=True)
        log_path.write_text(json.dumps(record(), indent=1))
        return ok

    def record(done=False):
        good = [p["value"] for p in probes if p["survives"]]
        bad = [p["value"] for p in probes if not p["survives"]]
        return {"fault": kind, "method": method, "baseline_consensus": baseline["consensus"],
                "criterion": (f">= {EXTRAPOLATION_NEEDS}/21 consensus and none diverged" if method == "extrapolation"
                              else f">= {baseline['consensus'] - SEED_MAY_LOSE}/21 consensus (fault-free "
                                   f"{baseline['consensus']} less {SEED_MAY_LOSE})"),
                "resolution": 0.025 if kind == "loss" else PERIOD,
                "largest_surviving": max(good, default=None), "smallest_failing": min(bad, default=None),
                "done": done, "probes": probes}

    if kind == "loss":
        lo, hi = 0.0, 1.0  # loss 0 is the period alone (assumed to survive); loss 1 delivers nothing
        resolution = 0.025
        for first in (0.2,):  # the table's value first: it is a row already run
            if probe(first):
                lo = first
            else:
                hi = first
        while hi - lo > resolution + 1e-12:
            mid = round((lo + hi) / 2, 4)
            if probe(mid):
                lo = mid
            else:
                hi = mid
    else:
        lo, hi = 0, None  # in periods
        d = 5
        while hi is None:  # double from the table's 50 ms until a delay fails
            if probe(d * PERIOD):
                lo, d = d, 2 * d
            else:
                hi = d
            if d > args.max_delay_periods:
                break
        while hi is not None and hi - lo > 1:
            mid = (lo + hi) // 2
            if probe(mid * PERIOD):
                lo = mid
            else:
                hi = mid
    result = record(done=True)
    log_path.write_text(json.dumps(result, indent=1))
    return result


def bisect_table(b: dict) -> str:
    unit = (lambda v: f"{100 * v:.1f}%") if b["fault"] == "loss" else (lambda v: f"{1000 * v:.0f} ms")
    lines = [f"### Bisection: {b['fault']}, method `{b['method']}` (survival: {b['criterion']})", "",
             f"largest surviving: {unit(b['largest_surviving']) if b['largest_surviving'] is not None else 'none'}"
             f"; smallest failing: {unit(b['smallest_failing']) if b['smallest_failing'] is not None else 'none found'}"
             f"{'' if b['done'] else ' (unfinished)'}", "",
             "| probe | value | consensus | lasting | diverged | survives | wall (s) |",
             "|---|---|---|---|---|---|---|"]
    for k, p in enumerate(b["probes"]):
        lines.append(f"| {k + 1} | {unit(p['value'])} | {p['consensus']}/{p['count']} | {p['lasting']}/{p['count']} "
                     f"| {p['diverged']}/{p['count']} | {'yes' if p['survives'] else 'no'} | {p['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- random graphs

def cost_order() -> list[tuple[int, float]]:
    """Graphs 0-49 with the cost measure ``P N M^1.5`` of experiments/random_graphs.py, cheapest first."""
    out = []
    for k in range(50):
        g = graph_of(k)
        n = g["n_agents"]
        graph = Graph(g["adjacency"], g["pinning"], supports=["extended"] * n)
        m = max(features(len(graph.support(i))) for i in range(n))
        p = max(150, math.ceil(1.5 * m))
        out.append((k, p * n * m ** 1.5))
    return sorted(out, key=lambda kc: (kc[1], kc[0]))


def run_graphs(args) -> list[dict]:
    folder = args.out / "graphs"
    folder.mkdir(parents=True, exist_ok=True)
    chosen = args.only or [k for k, _ in cost_order()[:args.graphs]]
    results = []
    for k in chosen:
        path = folder / f"graph_{k:02d}.json"
        if path.exists() and not args.redo:
            results.append(json.loads(path.read_text()))
            continue
        g = graph_of(k)
        # the stability gate linearises the whole network from every agent's current weights, which
        # no agent holds under a message period: aci.channels refuses it, so the ungated method runs
        sets = [f"network.period={PERIOD}", "network.loss=0.2", "network.delay=0.05",
                "extrapolation.stability_gate=false", *args.set]
        d = config_dict(g, "extrapolation", starts=args.starts, duration=args.graph_duration, step=0.01,
                        record_every=0.1, overrides=sets)
        run_dir = folder / "runs" / f"graph_{k:02d}"
        t0 = time.perf_counter()
        cfg = from_dict(d)
        require_fault_model(cfg)
        summary = run(cfg, run_dir, quiet=True, figures=False, overwrite=True).summary
        wall = time.perf_counter() - t0
        traj = Trajectory.load(run_dir / "trajectory.npz")
        per = summary["scenarios"]["per_scenario"] if "scenarios" in summary else None  # one start: none
        norms = np.linalg.norm(traj.x, axis=-1).max(axis=-1)  # (T, B)
        window = traj.times >= args.graph_window - 1e-9
        ttc = time_to_consensus(traj)
        ideal = copy.deepcopy(d)
        ideal.pop("network", None)  # the final policies' linearisation under ideal channels
        starts = []
        for b in range(args.starts):
            diverged = bool(per[b]["diverged"]) if per else bool(summary["diverged"])
            late = float(norms[window, b].max())
            starts.append({"start": b, "diverged": diverged, "max_norm_window": late,
                           "lasting_consensus": (not diverged) and late < CONSENSUS_TOL,
                           "time_to_consensus": float(ttc[b]), "total_cost": float(traj.cost[-1, b].sum()),
                           "final_max_real_part": final_max_real_part(ideal, traj, b) if not diverged else None})
        result = {"graph": k, "n_agents": g["n_agents"], "pinned": g["pinned"],
                  "unpinned_cycle": g["unpinned_cycle"], "max_features": g.get("max_features"),
                  "n_points": d["extrapolation"]["n_points"], "wall_s": wall, "overrides": sets, "starts": starts}
        (run_dir / "trajectory.npz").unlink(missing_ok=True)
        path.write_text(json.dumps(result, indent=1))
        print(f"graph {k}: N={g['n_agents']} lasting {sum(s['lasting_consensus'] for s in starts)}/{len(starts)} "
              f"diverged {sum(s['diverged'] for s in starts)} wall {wall:.0f} s", flush=True)
        results.append(result)
    (folder / "results.json").write_text(json.dumps(results, indent=1))
    return results


def graphs_table(results: list[dict]) -> str:
    pairs = [s for r in results for s in r["starts"]]
    n = len(pairs)
    lasting = sum(s["lasting_consensus"] for s in pairs)
    lines = [f"## Random graphs: 20% loss and 50 ms delay, 10 ms period ({len(results)} graphs, {n} starts)", "",
             f"lasting consensus: {lasting}/{n} ({lasting / max(n, 1):.0%}); diverged "
             f"{sum(s['diverged'] for s in pairs)}/{n}; wall {sum(r['wall_s'] for r in results):.0f} s", "",
             "| graph | N | pinned | cycle | max M | P | lasting | diverged | median t_c (s) | max ||x|| in window "
             "| final Re (max) | mean cost | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["starts"]
        t = [x["time_to_consensus"] for x in s if math.isfinite(x["time_to_consensus"])]
        re = [x["final_max_real_part"] for x in s if x["final_max_real_part"] is not None]
        costs = [x["total_cost"] for x in s if not x["diverged"]]
        lines.append(f"| {r['graph']} | {r['n_agents']} | {r['pinned']} | {'yes' if r['unpinned_cycle'] else 'no'} "
                     f"| {r['max_features']} | {r['n_points']} | {sum(x['lasting_consensus'] for x in s)}/{len(s)} "
                     f"| {sum(x['diverged'] for x in s)}/{len(s)} | {np.median(t) if t else math.inf:.2f} "
                     f"| {max(x['max_norm_window'] for x in s):.1e} | {max(re) if re else math.nan:.3f} "
                     f"| {np.mean(costs) if costs else math.nan:.2f} | {r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- the gauge

# the five-agent graph without the link 3 -> 1 (agent 1's Q_13 goes with it): the game after the failure
AFTER_FAILURE = ["graph.adjacency=[[0,0,0,0,0],[0,0,0,0,0],[1,0,0,0,0],[1,0,0,0,0],[0,1,0,0,0]]",
                 "agents.1.Q_neighbours={}", "agents.1.actor.initial_weights=[0.5, 1, 0]"]


def gauge_rows(args) -> list[dict]:
    """eps-Nash of scenario 0's final policies of every extrapolation fault row whose trajectory
    was kept, gauged as the game of ideal channels on the graph in force at the end (the failed
    link removed where it failed): the faults shape the policies, the game they are judged in is
    the paper's."""
    import torch

    from aci.experiment import build
    from aci.gauge import GaugeSettings, gauge
    from aci.shooting import ShootingGrid

    settings = GaugeSettings(grid=ShootingGrid(horizon=args.gauge_horizon, step=args.gauge_step,
                                               control_horizon=args.gauge_horizon / 2,
                                               control_step=2 * args.gauge_step),
                             max_iterations=args.gauge_iterations)
    out = []
    for fault in args.faults:
        row_path = args.out / "rows" / f"extrapolation__{fault}.json"
        gauge_path = args.out / "gauge" / f"extrapolation__{fault}.json"
        if gauge_path.exists() and not args.redo:
            out.append(json.loads(gauge_path.read_text()))
            continue
        if not row_path.exists():
            continue
        row = json.loads(row_path.read_text())
        npz = Path(row["run_dir"]) / "trajectory.npz"
        if not npz.exists() or row["per_start"][0]["diverged"]:
            continue
        traj = Trajectory.load(npz)
        failed = fault in ("failure", "combined")
        cfg = load_config(ROOT / METHODS["extrapolation"], ["device=cpu", *(AFTER_FAILURE if failed else [])])
        loop = build(cfg).loop
        as_tensor = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
        actor, critic = traj.last("actor_weights")[[0]].copy(), traj.last("critic_weights")[[0]].copy()
        if failed:  # agent 1's basis loses its e_3 block (slots 3..5, masked to zero by the failure)
            assert np.abs(actor[0, 0, 3:]).max() == 0, actor[0, 0]
            actor[0, 0, 3:] = 0.0
            critic[0, 0, 3:] = 0.0
        t0 = time.perf_counter()
        report = gauge(loop, as_tensor(traj.first("x")[[0]]), as_tensor(actor), as_tensor(critic), settings)
        report.pop("_arrays", None)
        sc = report["scenarios"][0]
        result = {"fault": fault, "scenario": 0, "wall_s": time.perf_counter() - t0,
                  "settings": report["settings"], "eps_nash": sc["eps_nash"],
                  "step_check": sc["step_check"], "max_tail_fraction": sc["max_tail_fraction"],
                  "agents": [{k: a[k] for k in ("agent", "J", "J_BR", "gap", "relative_gap")}
                             for a in sc["agents"]]}
        gauge_path.parent.mkdir(parents=True, exist_ok=True)
        gauge_path.write_text(json.dumps(result, indent=1, default=float))
        print(f"gauge {fault}: eps-Nash {result['eps_nash']:.3g} ({result['wall_s']:.0f} s)", flush=True)
        out.append(result)
    return out


def gauge_table(results: list[dict]) -> str:
    if not results:
        return ""
    st = results[0]["settings"]
    lines = [f"## The gauge: extrapolation, scenario 0 (T = {st['horizon']:g} s, RK4 {st['step']:g} s, "
             f"T_v = {st['control_horizon']:g} s, pieces {st['control_step']:g} s, "
             f"{st['max_iterations']} L-BFGS iterations)", "",
             "| fault | eps-Nash | J (1..5) | relative gap (1..5) | step check | wall (s) |",
             "|---|---|---|---|---|---|"]
    for r in results:
        costs = ", ".join(f"{a['J']:.3f}" for a in r["agents"])
        gaps = ", ".join(f"{a['relative_gap']:.1e}" for a in r["agents"])
        lines.append(f"| {FAULT_NAMES[r['fault']]} | {r['eps_nash']:.3g} | {costs} | {gaps} "
                     f"| {r['step_check']['max_relative_change_of_J_at_half_step']:.1e} | {r['wall_s']:.0f} |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- command line

def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/faults"))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--faults", nargs="+", default=list(FAULTS), choices=list(FAULTS))
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--window", type=float, default=20.0, help="lasting consensus over [window, T]")
    p.add_argument("--bisect", choices=["loss", "delay"])
    p.add_argument("--max-delay-periods", type=int, default=160, help="stop doubling the delay beyond this")
    p.add_argument("--graphs", type=int, default=0, help="run the G cheapest random graphs")
    p.add_argument("--only", type=int, nargs="*", help="random graphs: just these")
    p.add_argument("--starts", type=int, default=1, help="random graphs: starts per graph")
    p.add_argument("--graph-duration", type=float, default=30.0)
    p.add_argument("--graph-window", type=float, default=20.0)
    p.add_argument("--gauge", action="store_true", help="gauge scenario 0 of the extrapolation rows")
    p.add_argument("--gauge-horizon", type=float, default=20.0)
    p.add_argument("--gauge-step", type=float, default=0.0025)
    p.add_argument("--gauge-iterations", type=int, default=100)
    p.add_argument("--report", action="store_true", help="only tabulate what OUT holds")
    p.add_argument("--redo", action="store_true", help="rerun rows whose file exists")
    p.add_argument("--keep-trajectories", action="store_true", help="keep each row's trajectory.npz (the gauge)")
    p.add_argument("--set", action="append", default=[], help="an override for every run")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.report:
        pass
    elif args.gauge:
        gauge_rows(args)
    elif args.graphs or args.only:
        run_graphs(args)
    elif args.bisect:
        for method in args.methods:
            bisect(args.bisect, method, args)
    else:
        for method in args.methods:
            for fault in args.faults:
                evaluate(method, fault, FAULTS[fault], args)
                done = [r for r in rows_in(args.out) if r["method"] == method and r["fault"] in ("none", fault)]
                print(table(done).splitlines()[-1], flush=True)
    print(write_tables(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
