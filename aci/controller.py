"""A learnt controller as an object: every agent's policy and value, frozen, at any network state.

    import aci
    controller = aci.Controller.from_run("runs/five_agents__0__...")   # or result.controller
    u = controller.policy(x)       # x (N, n) or (..., N, n), numpy or torch -> u (..., N, m)
    V = controller.value(x)        # (..., N): each agent's critic value at x
    controller.save("five.pt"); aci.Controller.load("five.pt")

The policy is the actor's, ``u_i(x) = -1/2 R_i^-1 g_i(x_i)' L_sigma_i(E_i) Wa_i``
(docs/method.md#critic-and-actor), computed by the closed loop's own code
(:meth:`aci.closed_loop.ClosedLoop.policy_terms`) with the run's final actor weights ``Wa``: it
is the control the closed loop applies at that state, without the probe. The value is the
critic's ``V_i(x) = Wc_i' sigma_i(E_i)`` with the final critic weights, ``E_i`` the errors
``e_k = Upsilon_k(x)`` over agent ``i``'s support. A state ``x`` is the network's: every agent's
``x_i`` (the leader at the origin), shape (N, n), or a batch (..., N, n).

A saved controller (:meth:`Controller.save`) is one small file: the run's resolved config (YAML),
the final weights, the run's ``x(0)`` and where it came from; :meth:`Controller.load` builds the
network from the config again, so the config must load (a user model by its ``module:Class``
path must be importable). ``python -m aci.gauge FILE`` gauges a saved controller
(:func:`aci.gauge.gauge_run` takes the object too).
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np
import torch

from .config import ExperimentConfig, from_dict
from .experiment import build
from .rundir import finished_run_summary
from .trajectory import Trajectory, atomic_write

FORMAT = 1
"""The format of a saved controller's file."""


class ControllerError(ValueError):
    """A run or a file that holds no usable controller; the message says why and what to do."""


def _finished_run(run_dir: Path, scenario: int) -> tuple[dict, Trajectory]:
    """The summary and trajectory of the run in ``run_dir``, checked to hold a learnt
    (not diverged) scenario ``scenario``."""
    summary = finished_run_summary(
        run_dir, ControllerError,
        not_a_directory="is not a run directory (python -m aci.train --out DIR writes one)",
        diverged="its weights are no learnt controller")
    traj = Trajectory.load(run_dir / "trajectory.npz")
    _check_scenario(summary, traj.x.shape[1], scenario, run_dir)
    return summary, traj


def _check_scenario(summary: dict, B: int, scenario: int, run_dir) -> None:
    """``scenario`` is one of the run's ``B`` and did not diverge."""
    if isinstance(scenario, bool) or not (isinstance(scenario, int) and 0 <= scenario < B):
        raise ControllerError(f"scenario {scenario!r}: the run in {run_dir} has scenarios 0..{B - 1}")
    per = (summary.get("scenarios") or {}).get("per_scenario")
    if per is not None and per[scenario].get("diverged"):
        raise ControllerError(f"scenario {scenario} of the run in {run_dir} diverged; its weights "
                              f"are no learnt controller: choose another scenario")


@dataclass(frozen=True)
class _Source:
    """Where a controller's weights come from (recorded in its file)."""

    run_dir: str | None
    scenario: int
    time: float


class Controller:
    """Every agent's frozen policy and value (module docstring).

    Parameters
    ----------
    config : ExperimentConfig
        The run's config: graph, dynamics, bases, ``R_i`` (built again here, on the CPU).
    actor_weights, critic_weights : array (N, M)
        The final ``Wa`` and ``Wc``, zero-padded to the largest basis ``M`` (as
        ``trajectory.npz`` holds them), or a list of N vectors of each agent's size ``M_i``.
    x0 : array (N, n), optional
        The run's initial state (the gauge's default start).
    """

    def __init__(self, config: ExperimentConfig, actor_weights, critic_weights, x0=None, *,
                 source: _Source | None = None):
        self.config = config
        if config.device != "cpu":
            config = from_dict({**config.to_dict(), "device": "cpu"})
        cfg = config
        x_start = np.array([a.x0 for a in cfg.agents], dtype=float) if x0 is None else x0
        experiment = build(cfg, batch_x0=np.asarray(x_start, dtype=float)[None], seeds=[cfg.seed])
        self.loop = experiment.loop
        self.dtype = self.loop.input_weights.dtype
        self.n_agents, self.n_states = self.loop.n_agents, self.loop.n_states
        self.n_inputs, self.n_basis = self.loop.n_inputs, list(self.loop.critic.basis.n_basis_per_agent)
        self.actor_weights = self._padded(actor_weights, "actor_weights")
        self.critic_weights = self._padded(critic_weights, "critic_weights")
        self.x0 = torch.as_tensor(np.asarray(x_start, dtype=float), dtype=self.dtype)
        self.source = source or _Source(None, 0, float("nan"))

    def _padded(self, weights, name: str) -> torch.Tensor:
        """``weights`` as (N, M) zero-padded, checked against the bases' sizes."""
        N, M = self.n_agents, max(self.n_basis)
        if isinstance(weights, (list, tuple)) and len(weights) == N and not np.isscalar(weights[0]):
            out = torch.zeros(N, M, dtype=self.dtype)
            for i, (w, size) in enumerate(zip(weights, self.n_basis, strict=True)):
                w = torch.as_tensor(np.asarray(w, dtype=float) if not torch.is_tensor(w) else w,
                                    dtype=self.dtype).reshape(-1)
                if w.numel() != size:
                    raise ControllerError(f"{name}: agent {i + 1}'s basis has {size} functions, "
                                          f"got {w.numel()} weights")
                out[i, :size] = w
            return out
        w = torch.as_tensor(weights if torch.is_tensor(weights) else np.asarray(weights, float),
                            dtype=self.dtype)
        if tuple(w.shape) != (N, M):
            raise ControllerError(f"{name}: expected shape ({N}, {M}) (agents, largest basis), "
                                  f"got {tuple(w.shape)}")
        return (w * self.loop.critic.mask).clone()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_run(cls, run_dir: str | PathLike, scenario: int = 0) -> Controller:
        """The controller a finished (or interrupted) run has learnt: scenario ``scenario``'s
        weights at its last record, with the run's config and ``x(0)``."""
        from .config import ConfigError, load_config

        run_dir = Path(run_dir)
        _, traj = _finished_run(run_dir, scenario)
        try:
            cfg = load_config(run_dir / "config.yaml", ["device=cpu"])
        except ConfigError as err:
            raise ControllerError(f"{run_dir / 'config.yaml'}: {err}") from None
        return cls(cfg, traj.actor_weights[-1, scenario], traj.critic_weights[-1, scenario],
                   traj.x[0, scenario], source=_Source(str(run_dir), scenario, float(traj.times[-1])))

    @classmethod
    def from_result(cls, result, scenario: int = 0) -> Controller:
        """The controller of an :class:`aci.api.RunResult` (``result.controller``)."""
        traj = result.trajectory
        if result.status == "diverged":
            raise ControllerError(f"the run in {result.run_dir} diverged; its weights are no "
                                  f"learnt controller")
        _check_scenario(result.summary, traj.x.shape[1], scenario, result.run_dir)
        return cls(result.config, traj.actor_weights[-1, scenario], traj.critic_weights[-1, scenario],
                   traj.x[0, scenario],
                   source=_Source(str(result.run_dir), scenario, float(traj.times[-1])))

    def save(self, path: str | PathLike) -> None:
        """One file (``torch.save`` of plain data, written atomically): the config as YAML, the
        final weights (N, M), ``x(0)`` and the source."""
        data = {"format": FORMAT, "config": self.config.to_yaml(),
                "actor_weights": self.actor_weights.cpu(), "critic_weights": self.critic_weights.cpu(),
                "x0": self.x0.cpu(), "source": {"run_dir": self.source.run_dir,
                                                "scenario": self.source.scenario,
                                                "time": self.source.time}}
        atomic_write(Path(path), lambda f: torch.save(data, f), binary=True)

    @classmethod
    def load(cls, path: str | PathLike) -> Controller:
        """A controller saved by :meth:`save`."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise ControllerError(f"no controller file {str(path)!r}")
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported the same way
            raise ControllerError(f"cannot read the controller {str(path)!r}: {err}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ControllerError(f"{str(path)!r} is not a controller file of format {FORMAT} "
                                  f"(Controller.save writes one)")
        cfg = from_dict(yaml.safe_load(data["config"]))
        return cls(cfg, data["actor_weights"], data["critic_weights"], data["x0"],
                   source=_Source(**data["source"]))

    # ------------------------------------------------------------------ evaluation
    def _states(self, x) -> tuple[torch.Tensor, tuple, object]:
        """``x`` (..., N, n) as a flat batch (P, N, n) of the loop's dtype, the leading shape,
        and how to give results back (numpy, or torch of x's dtype and device)."""
        is_torch = torch.is_tensor(x)
        X = x.detach() if is_torch else torch.as_tensor(np.asarray(x, dtype=float))
        if X.ndim < 2 or tuple(X.shape[-2:]) != (self.n_agents, self.n_states):
            raise ControllerError(f"a network state has shape (N, n) = ({self.n_agents}, "
                                  f"{self.n_states}), or (..., {self.n_agents}, {self.n_states}) "
                                  f"for a batch; got {tuple(X.shape)}")
        lead = tuple(X.shape[:-2])
        back = ((lambda v: v.to(dtype=x.dtype, device=x.device)) if is_torch
                else (lambda v: v.numpy()))
        return X.to(self.dtype).reshape(-1, self.n_agents, self.n_states), lead, back

    def policy(self, x):
        """Every agent's control ``u_i(x)`` (..., N, m) at network states ``x`` (..., N, n):
        the actor's policy with the final ``Wa`` (no probe), as the closed loop computes it."""
        X, lead, back = self._states(x)
        with torch.no_grad():
            W = self.actor_weights.expand(X.shape[0], -1, -1)
            u = self.loop.policy_terms(self.loop.ops.upsilon(X), X, W)[-1]
        return back(u.reshape(*lead, self.n_agents, self.n_inputs))

    __call__ = policy

    def value(self, x):
        """Every agent's critic value ``V_i(x) = Wc_i' sigma_i(E_i)`` (..., N) at ``x`` (..., N, n)."""
        X, lead, back = self._states(x)
        with torch.no_grad():
            E = self.loop.ops.gather_neighbourhood(self.loop.ops.upsilon(X))
            sigma, _ = self.loop.critic.basis(E)
            V = (sigma * self.critic_weights).sum(-1)
        return back(V.reshape(*lead, self.n_agents))

    def rate(self, x):
        """``x' = f(x) + g(x) u(x)`` (..., N, n): the true network under the policy, for a
        simulation of one's own (e.g. ``scipy.integrate.solve_ivp`` on the flattened state)."""
        X, lead, back = self._states(x)
        with torch.no_grad():
            W = self.actor_weights.expand(X.shape[0], -1, -1)
            *_, g, u = self.loop.policy_terms(self.loop.ops.upsilon(X), X, W)
            dx = self.loop.dynamics.drift(X) + (g @ u[..., None])[..., 0]
        return back(dx.reshape(*lead, self.n_agents, self.n_states))

    def gauge_inputs(self):
        """What :func:`aci.gauge.gauge` takes: the loop (float64), ``x0`` (1, N, n) and the
        weights (1, N, M)."""
        loop = self
        if self.dtype != torch.float64:
            loop = Controller(from_dict({**self.config.to_dict(), "dtype": "float64"}),
                              self.actor_weights, self.critic_weights, self.x0, source=self.source)
        return (loop.loop, loop.x0[None].to(torch.float64), loop.actor_weights[None].to(torch.float64),
                loop.critic_weights[None].to(torch.float64))

    def __repr__(self) -> str:
        where = f" from {self.source.run_dir} (scenario {self.source.scenario}, t = {self.source.time:g} s)" \
            if self.source.run_dir else ""
        return (f"Controller({self.config.name!r}: {self.n_agents} agents, n = {self.n_states}, "
                f"m = {self.n_inputs}, bases {self.n_basis}{where})")
