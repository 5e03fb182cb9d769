"""Deeper critics: the quadratic basis against polynomial and MLP bases.

The critic stays linear in its weights, ``Vhat_i = Wc_i' sigma_i(E_i)``; only the features change
(``basis.kind``, :mod:`aci.basis`). For each basis:

- single agent (``configs/single_agent.yaml``, where ``e = x``): the learnt value on a 21 x 21
  grid of states in [-2, 2]^2 against the exact ``V* = 0.5 x1^2 + x2^2`` (max and RMS of
  ``|Vhat - V*|``), the HJB residual of the learnt value ``H = grad Vhat' (f + g u) + x' Q x +
  u' R u`` with ``u = -1/2 R^-1 g' grad Vhat`` and the paper's exact ``f, g`` (zero for V*), and,
  where the basis contains ``[e1^2, e2^2, e1 e2]`` (quadratic, polynomial), the weight error
  against ``W* = [0.5, 1, 0, 0, ...]``;
- five agents (``configs/five_agents.yaml``, every agent's basis swapped; agent 1 keeps "no
  cross terms" where the basis has cross terms): accumulated cost per agent, time to consensus
  (the first time after which ``max_i ||x_i|| < 0.01`` for the rest of the run), whether the
  critic weights converged (``max |Wc(T) - Wc(0.9 T)| < 1e-3`` over all agents) and whether the
  run diverged.

Initial weights: the configs start the quadratic critic (and actor) at given weights ``W0``, i.e.
at the value ``V0(E) = W0' sigma_quadratic(E)``. Every other basis starts at the least-squares fit
of the same ``V0`` on 2000 points uniform in [-3, 3]^D (exact for the polynomial basis, which
contains the quadratic monomials), so that all bases start from (nearly) the same policy.

    python experiments/deeper_critic.py [--bases quadratic,polynomial,mlp] [--out runs/deeper_critic]
        [--single-duration 40] [--network-duration 30] [--quick]
    python experiments/deeper_critic.py --agent4 [--agent4-bases baseline,quadratic_extended,...]
        [--out runs/deeper_critic_agent4]

``--agent4``: agent 4's basis on configs/five_agents_extrapolation.yaml, each run gauged
(:func:`agent4_study`; docs/results/deeper-critics.md#agent-4).

``--quick`` (the test suite): 0.1 s runs, eager, a 4-unit MLP and degree 3.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import run_config, write  # noqa: E402

from aci.admissible import bounded_least_squares  # noqa: E402
from aci.autodiff import value_and_jacobian  # noqa: E402
from aci.basis import QuadraticBasis, build_basis  # noqa: E402
from aci.config import BasisConfig, from_dict, load_raw  # noqa: E402
from aci.dynamics import PaperAgent  # noqa: E402
from aci.graph import Graph  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SINGLE = "configs/single_agent.yaml"
NETWORK = "configs/five_agents.yaml"
BASES = {
    # name: basis config (YAML fields of aci.config.BasisConfig); quadratic from the configs.
    "quadratic": None,
    "polynomial": {"kind": "polynomial", "degree": 4},
    "mlp": {"kind": "mlp", "hidden": [32], "activation": "softplus", "seed": 0},
    "mlp2": {"kind": "mlp", "hidden": [16, 16], "activation": "tanh", "seed": 0},
}
QUICK_BASES = {"quadratic": None, "polynomial": {"kind": "polynomial", "degree": 3},
               "mlp": {"kind": "mlp", "hidden": [4], "activation": "softplus", "seed": 0},
               "mlp2": {"kind": "mlp", "hidden": [3, 4], "activation": "tanh", "seed": 0}}
CONSENSUS_TOL = 0.01
WEIGHT_TOL = 1e-3
FIT_MAX_NORM = 50.0
"""Half the five-agent actor's projection bound (100): the fitted ``Wa(0)`` must start inside it."""
GRID = np.linspace(-2.0, 2.0, 21)


def basis_spec(spec, quadratic_cfg: dict) -> dict:
    """The agent's basis config: ``spec`` with the quadratic one's ``cross_terms`` (if it uses them)."""
    if spec is None:
        return dict(quadratic_cfg)
    out = dict(spec)
    if out["kind"] == "polynomial":
        out["cross_terms"] = quadratic_cfg.get("cross_terms", True)
    return out


def fitted_weights(basis, quadratic, w0, n_inputs, max_norm=FIT_MAX_NORM, seed=0):
    """Weights of ``basis`` fitted to the value ``w0' quadratic(E)`` on 2000 points in [-3, 3]^D.

    Ridge regression ``min ||F w - V0||^2 + lam ||w||^2``, ``lam = rho tr(F'F) / M``, with the
    smallest ``rho`` in 0, 1e-10, 1e-8, ..., 1 whose ``||w|| <= max_norm`` (random features fit a
    quadratic only with large, cancelling weights). Returns the weights and the relative RMS error
    of the fitted initial value.
    """
    gen = torch.Generator().manual_seed(seed)
    E = 6 * torch.rand(2000, n_inputs, generator=gen, dtype=torch.float64) - 3
    with torch.no_grad():
        target = quadratic(E) @ torch.as_tensor(w0, dtype=torch.float64)
        F = basis(E)
    w, error = bounded_least_squares(F, target, max_norm)
    return w.tolist(), error


def with_basis(raw: dict, spec) -> tuple[dict, float]:
    """``raw`` with every agent's basis replaced by ``spec`` and its initial weights refitted;
    and the largest relative RMS error of a fitted initial value."""
    raw = copy.deepcopy(raw)
    cfg = from_dict(raw)
    graph = Graph.from_config(cfg)
    defaults = raw.get("agent_defaults") or {}
    fit_errors = []
    for i, agent_cfg in enumerate(cfg.agents):
        k = len(graph.support(i))
        entry = raw["agents"].setdefault(i + 1, {}) or {}
        raw["agents"][i + 1] = entry
        quad_cfg = {**(defaults.get("basis") or {}), **(entry.get("basis") or {})}
        entry["basis"] = basis_spec(spec, quad_cfg)
        if spec is None:
            continue
        quadratic = QuadraticBasis(k, 2, cross_terms=agent_cfg.basis.cross_terms)
        basis = build_basis(BasisConfig(**entry["basis"]), k, 2)
        for part in ("critic", "actor"):
            w0 = getattr(agent_cfg, part).initial_weights
            w0 = np.full(quadratic.n_basis, float(w0)) if np.isscalar(w0) else np.asarray(w0, float)
            entry.setdefault(part, {})
            w, error = fitted_weights(basis, quadratic, w0, 2 * k)
            entry[part] = {**entry[part], "initial_weights": w}
            fit_errors.append(error)
    return raw, max(fit_errors, default=0.0)


def hjb_on_grid(basis, weights):
    """``Vhat``, ``V*`` and the HJB residual of ``Vhat`` on the grid (single agent, Q = I, R = 1)."""
    x1, x2 = np.meshgrid(GRID, GRID, indexing="ij")
    x = torch.as_tensor(np.stack([x1, x2], axis=-1).reshape(-1, 2))
    w = torch.as_tensor(weights, dtype=torch.float64)
    with torch.no_grad():
        sigma, jac = value_and_jacobian(basis, x)  # (G, M), (G, M, 2)
    value = sigma @ w
    grad = torch.einsum("gmd,m->gd", jac, w)
    agent = PaperAgent()
    f = agent.drift(x[:, None])[:, 0]
    g = agent.input_gain(x[:, None])[:, 0, :, 0]  # (G, 2)
    u = -0.5 * (g * grad).sum(-1)
    residual = (grad * (f + g * u[:, None])).sum(-1) + (x * x).sum(-1) + u * u
    v_star = PaperAgent.optimal_value(x)
    shape = x1.shape
    return value.reshape(shape).numpy(), v_star.reshape(shape).numpy(), residual.reshape(shape).numpy()


def single_agent(name, spec, args):
    raw = load_raw(ROOT / SINGLE)
    raw["solver"] = {**raw["solver"], "duration": args.single_duration, "compile": not args.no_compile}
    if args.quick:
        raw["solver"]["step_size"] = 1e-3
    raw, fit_error = with_basis(raw, spec)
    cfg = from_dict(raw)
    traj, result, wall = run_config(cfg)
    diverged = bool(np.isfinite(result.diverged_at[0].item()))
    w = traj.critic_weights_of(0)[-1]
    basis = build_basis(cfg.agents[0].basis, 1, 2)
    value, v_star, residual = hjb_on_grid(basis, w)
    row = {"basis": name, "spec": dataclasses.asdict(cfg.agents[0].basis), "n_basis": int(len(w)),
           "diverged": diverged, **divergence(result), "final_state_norm": float(np.linalg.norm(traj.x[-1, 0, 0])),
           "value_error_max": float(np.abs(value - v_star).max()),
           "value_error_rms": float(np.sqrt(np.mean((value - v_star) ** 2))),
           "hjb_residual_max": float(np.abs(residual).max()),
           "hjb_residual_rms": float(np.sqrt(np.mean(residual**2))),
           "critic_weights": w.tolist(), "initial_fit_error": fit_error, "wall_time_s": wall}
    if cfg.agents[0].basis.kind in ("quadratic", "polynomial"):
        w_star = np.zeros(len(w))
        w_star[:3] = [0.5, 1.0, 0.0]  # [e1^2, e2^2, e1 e2] come first in both
        row["weight_error_max"] = float(np.abs(w - w_star).max())
        row["weight_error_higher_max"] = float(np.abs(w[3:]).max()) if len(w) > 3 else 0.0
    return row, residual, value - v_star


def divergence(result) -> dict:
    """When and why the run stopped as diverged (``None`` if it did not)."""
    t = result.diverged_at[0].item()
    return {"diverged_at": t if np.isfinite(t) else None, "divergence": result.divergence.get(0)}


def yes_no(r) -> str:
    return f"at {r['diverged_at']:.2f} s" if r["diverged"] else "no"


def time_to_consensus(times, x, tol=CONSENSUS_TOL) -> float:
    """First time after which ``max_i ||x_i|| < tol`` for the rest of the run (nan: never)."""
    worst = np.linalg.norm(x, axis=-1).max(axis=-1)  # (T,)
    outside = np.flatnonzero(~(worst < tol))
    if outside.size == 0:
        return float(times[0])
    if outside[-1] == len(times) - 1:
        return float("nan")
    return float(times[outside[-1] + 1])


def network(name, spec, args):
    raw = load_raw(ROOT / NETWORK)
    raw["solver"] = {**raw["solver"], "duration": args.network_duration, "compile": not args.no_compile}
    raw, fit_error = with_basis(raw, spec)
    cfg = from_dict(raw)
    traj, result, wall = run_config(cfg)
    diverged = bool(np.isfinite(result.diverged_at[0].item()))
    T = len(traj.times)
    late = int(round(0.9 * (T - 1)))
    change = max(float(np.abs(traj.critic_weights_of(i)[-1] - traj.critic_weights_of(i)[late]).max())
                 for i in range(cfg.n_agents))
    return {"basis": name, "n_basis": list(traj.n_basis), "diverged": diverged, **divergence(result),
            "cost": traj.cost[-1, 0].tolist(),
            "final_state_norm": np.linalg.norm(traj.x[-1, 0], axis=-1).tolist(),
            "time_to_consensus": time_to_consensus(traj.times, traj.x[:, 0]),
            "weight_change_last_10pct": change,
            "weights_converged": (not diverged) and change < WEIGHT_TOL, "initial_fit_error": fit_error,
            "wall_time_s": wall, "times": traj.times[::10].tolist(),
            "max_state_norm": np.linalg.norm(traj.x[::10, 0], axis=-1).max(axis=-1).tolist()}


def fmt(v, spec=".3g"):
    return "—" if v is None else ("nan" if isinstance(v, float) and np.isnan(v) else format(v, spec))


def table(single_rows, network_rows, args) -> str:
    lines = [f"# Deeper critics (`experiments/deeper_critic.py`{' --quick' if args.quick else ''})", "",
             f"Single agent (`{SINGLE}`, {args.single_duration:g} s), learnt value on a 21 x 21 grid "
             "of [-2, 2]^2 against V* = 0.5 x1^2 + x2^2; HJB residual of the learnt value (0 for V*). "
             "V0 fit error: relative RMS error of the fitted initial value (largest over agents).", "",
             "| basis | M | diverged | max \\|Wc − W*\\| | max \\|higher-order Wc\\| | max \\|V̂ − V*\\| | "
             "RMS \\|V̂ − V*\\| | max \\|HJB\\| | RMS HJB | ‖x(T)‖ | V0 fit error | wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in single_rows:
        lines.append(
            f"| {r['basis']} ({describe(r['spec'])}) | {r['n_basis']} | {yes_no(r)} | "
            f"{fmt(r.get('weight_error_max'))} | {fmt(r.get('weight_error_higher_max'))} | "
            f"{fmt(r['value_error_max'])} | {fmt(r['value_error_rms'])} | {fmt(r['hjb_residual_max'])} | "
            f"{fmt(r['hjb_residual_rms'])} | {fmt(r['final_state_norm'], '.2e')} | "
            f"{fmt(r['initial_fit_error'], '.1e')} | "
            f"{r['wall_time_s']:.0f} |")
    lines += ["", f"Five agents (`{NETWORK}`, {args.network_duration:g} s): accumulated cost per agent; "
              f"time to consensus = first time after which max_i ‖x_i‖ < {CONSENSUS_TOL} for the rest of the "
              f"run; weights converged = max \\|Wc(T) − Wc(0.9 T)\\| < {WEIGHT_TOL} over all agents; diverged: "
              "the run stopped at the divergence check (|x| > solver.divergence_bound = 1e6, non-finite, or "
              "a critic gain no longer positive definite; the costs are then those up to that time).", "",
              "| basis | M_i | diverged | cost 1 | cost 2 | cost 3 | cost 4 | cost 5 | time to consensus (s) | "
              "max ‖x_i(T)‖ | weights converged (last-10% change) | V0 fit error | wall (s) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in network_rows:
        costs = " | ".join(fmt(c) for c in r["cost"])
        lines.append(
            f"| {r['basis']} | {','.join(map(str, r['n_basis']))} | {yes_no(r)} | {costs} | "
            f"{fmt(r['time_to_consensus'])} | {fmt(max(r['final_state_norm']), '.2e')} | "
            f"{r['weights_converged']} ({fmt(r['weight_change_last_10pct'], '.2e')}) | "
            f"{fmt(r['initial_fit_error'], '.1e')} | {r['wall_time_s']:.0f} |")
    stopped = [f"- {r['basis']} ({part}): {r['divergence']}" for part, rows in
               (("single agent", single_rows), ("five agents", network_rows)) for r in rows if r["diverged"]]
    if stopped:
        lines += ["", "Divergence messages:", "", *stopped]
    return "\n".join(lines) + "\n"


def describe(spec: dict) -> str:
    keep = {k: v for k, v in spec.items() if v is not None and k != "kind"}
    if spec["kind"] not in ("quadratic", "polynomial"):
        keep.pop("cross_terms", None)
    return ", ".join(f"{k} {v}" for k, v in keep.items())


def figure(path: Path, single_rows, residuals, value_errors, network_rows):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(single_rows), 2)
    fig = plt.figure(figsize=(3.2 * n, 10.0))
    grid = fig.add_gridspec(3, n)
    extent = [GRID[0], GRID[-1], GRID[0], GRID[-1]]
    for row, (data, label) in enumerate(((residuals, "|HJB residual|"), (value_errors, "|V̂ − V*|"))):
        logs = [np.log10(np.abs(d) + 1e-8) for d in data]  # floor at 1e-8: the origin is exact
        vmin, vmax = -8, max(float(np.max(v)) for v in logs)
        for k, r in enumerate(single_rows):
            ax = fig.add_subplot(grid[row, k])
            im = ax.imshow(logs[k].T, origin="lower", extent=extent, cmap="viridis", vmin=vmin, vmax=vmax)
            ax.set_title(f"single agent, {r['basis']}:\nlog10 {label}", fontsize=9)
            ax.set_xlabel("x1")
            ax.set_ylabel("x2")
            fig.colorbar(im, ax=ax, fraction=0.046)
    half = n // 2
    ax = fig.add_subplot(grid[2, :half])
    width = 0.8 / max(len(network_rows), 1)
    agents = np.arange(1, 6)
    for k, r in enumerate(network_rows):
        ax.bar(agents + (k - (len(network_rows) - 1) / 2) * width, r["cost"], width,
               label=r["basis"] + (" (diverged)" if r["diverged"] else ""))
    ax.set_xlabel("agent")
    ax.set_ylabel("accumulated cost")
    ax.set_yscale("log")
    ax.set_title("Five agents: accumulated cost per agent", fontsize=9)
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[2, half:])
    for r in network_rows:
        ax.semilogy(r["times"], r["max_state_norm"], label=r["basis"])
    ax.axhline(CONSENSUS_TOL, color="k", lw=0.8, ls="--")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("max_i ||x_i||")
    ax.set_title("Five agents: distance from consensus", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bases", default=None, help="comma-separated subset of " + ", ".join(BASES))
    p.add_argument("--single-duration", type=float, default=40.0)
    p.add_argument("--network-duration", type=float, default=30.0)
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny setting for the test suite")
    p.add_argument("--out", default="runs/deeper_critic")
    args = p.parse_args(argv)
    registry = QUICK_BASES if args.quick else BASES
    if args.quick:
        args.single_duration, args.network_duration, args.no_compile = 0.1, 0.1, True
    names = list(registry) if args.bases is None else args.bases.split(",")
    unknown = [b for b in names if b not in registry]
    if unknown:
        p.error(f"unknown basis {unknown[0]!r}; valid: {', '.join(registry)}")
    single_rows, residuals, value_errors, network_rows = [], [], [], []
    for name in names:
        row, residual, value_error = single_agent(name, registry[name], args)
        single_rows.append(row)
        residuals.append(residual)
        value_errors.append(value_error)
        print(f"single agent, {name}: {row['value_error_max']:.3g} max |Vhat - V*|, "
              f"{row['hjb_residual_max']:.3g} max |HJB|, {row['wall_time_s']:.0f} s", flush=True)
    for name in names:
        row = network(name, registry[name], args)
        network_rows.append(row)
        print(f"five agents, {name}: cost {[round(c, 3) for c in row['cost']]}, consensus at "
              f"{row['time_to_consensus']:.3g} s, {row['wall_time_s']:.0f} s", flush=True)
    out = Path(args.out)
    text = table(single_rows, network_rows, args)
    write(out / "results.md", text, {"single_agent": single_rows, "five_agents": network_rows,
                                     "args": vars(args)})
    figure(out / "deeper_critic.png", single_rows, residuals, value_errors, network_rows)
    print(text)
    return text


# ----------------------------------------------------------------------------- agent 4 on the extrapolation network
# `python experiments/deeper_critic.py --agent4 [--agent4-bases baseline,quadratic_extended,...]`: the
# paper's network learnt with extrapolation (configs/five_agents_extrapolation.yaml), agent 4's basis
# swapped, each run gauged at the gauge's default grid (python -m aci.gauge). Agent 4's Nash value
# depends on e_3 (docs/nash.md#findings), which its neighbourhood basis sigma_4(e_1, e_4) cannot hold.
# Agent 4's actor starts at `lqr` in every variant: exactly the config's own block W* = [0.5, 1, 0] in
# a quadratic or polynomial basis (d_4 + a_40 = 1), its least-squares fit in an MLP.
EXTRAPOLATION_NETWORK = "configs/five_agents_extrapolation.yaml"
AGENT4_BASES = {
    "baseline": [],
    "quadratic_extended": ["agents.4.actor.initial_weights=lqr", "agents.4.basis.support=extended"],
    # 65 features over E_4 = (e_1, e_4): more points than features (the default 50 are fewer)
    "polynomial4": ["agents.4.actor.initial_weights=lqr", "agents.4.basis.kind=polynomial",
                    "agents.4.basis.degree=4", "extrapolation.n_points=150"],
    "mlp32": ["agents.4.actor.initial_weights=lqr", "agents.4.basis.kind=mlp", "agents.4.basis.hidden=[32]"],
    # over the extended support S_4 = (e_1, e_3, e_4): 203 features, P = max(150, ceil(1.5 M)) points
    # (docs/results/random-graphs.md's n_points rule)
    "polynomial4_extended": ["agents.4.actor.initial_weights=lqr", "agents.4.basis.support=extended",
                             "agents.4.basis.kind=polynomial", "agents.4.basis.degree=4",
                             "extrapolation.n_points=305"],
    "mlp32_extended": ["agents.4.actor.initial_weights=lqr", "agents.4.basis.support=extended",
                       "agents.4.basis.kind=mlp", "agents.4.basis.hidden=[32]"],
}


def agent4_study(names, out: Path) -> list:
    """Train and gauge each variant (subprocesses: the runs' own CLIs); per variant the gauge's
    ``J_i``, ``gap_i`` and relative gap of every agent (scenario 0)."""
    import json
    import subprocess

    rows = []
    for name in names:
        run_dir = out / name
        sets = [a for s in AGENT4_BASES[name] for a in ("--set", s)]
        subprocess.run([sys.executable, "-m", "aci.train", "--config", EXTRAPOLATION_NETWORK, "--out",
                        str(run_dir), "--overwrite", "--quiet", "--no-figures", *sets], check=True, cwd=ROOT)
        subprocess.run([sys.executable, "-m", "aci.gauge", str(run_dir), "--no-figure"], check=True, cwd=ROOT)
        report = json.loads((run_dir / "gauge.json").read_text())
        agents = report["scenarios"][0]["agents"]
        rows.append({"basis": name, "overrides": AGENT4_BASES[name],
                     "J": [a["J"] for a in agents], "gap": [a["gap"] for a in agents],
                     "relative_gap": [a["relative_gap"] for a in agents]})
        print(f"agent 4 {name}: relative gaps {[f'{g:.3%}' for g in rows[-1]['relative_gap']]}", flush=True)
    return rows


def agent4_table(rows) -> str:
    lines = ["| agent 4's basis | " + " | ".join(f"agent {i} rel. gap" for i in range(1, 6)) + " | agent 4 J | gap |",
             "|---" * 8 + "|"]
    for r in rows:
        lines.append(f"| {r['basis']} | " + " | ".join(f"{g:.2%}" for g in r["relative_gap"])
                     + f" | {r['J'][3]:.4f} | {r['gap'][3]:.4g} |")
    return "\n".join(lines)


def agent4_main(argv=None):
    p = argparse.ArgumentParser(description="agent 4's basis on the extrapolation network, gauged")
    p.add_argument("--agent4", action="store_true", required=True)
    p.add_argument("--agent4-bases", default=",".join(AGENT4_BASES))
    p.add_argument("--out", default="runs/deeper_critic_agent4")
    args = p.parse_args(argv)
    rows = agent4_study(args.agent4_bases.split(","), Path(args.out))
    write(Path(args.out) / "results.md", agent4_table(rows) + "\n", rows)
    print(agent4_table(rows))
    return rows


if __name__ == "__main__":
    agent4_main() if "--agent4" in sys.argv else main()
