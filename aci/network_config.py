"""The communication network's fault model: the ``network`` section of a config.

Without it (the defaults) every agent reads its neighbours' quantities exactly and at once, as
the paper's analysis assumes: *ideal channels*. With a message ``period``, everything agent ``i``
reads of another agent travels as a message on an edge of the graph, sent every ``period``
seconds and held by the receiver until the next one arrives (:mod:`aci.channels`); ``loss`` drops
each message independently, ``delay`` delivers it a whole number of periods late (per hop), and
``failures`` remove links for good at given times (:mod:`aci.link_failures`).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class NetworkConfig:
    """Messages between the agents, and the faults of the network that carries them."""

    period: float | None = None
    """Seconds between two messages on every edge, a whole number of integration steps; ``null``:
    ideal channels (each agent reads the others' current values, as without this section)."""
    loss: float = 0.0
    """Probability in ``[0, 1)`` that a message on an edge is lost, independently for every edge
    and message; the receiver then holds the last value it received. Needs ``period``."""
    delay: float = 0.0
    """Seconds from sending to delivery on each edge, a whole number of periods: a quantity relayed
    over two edges is two delays old. Needs ``period``."""
    seed: int | None = None
    """Keys the loss draws with the scenario and the message's index; ``null``: the experiment's
    ``seed``."""
    failures: list = field(default_factory=list)
    """Links that fail for good: ``{time: 10.0, receiver: 1, sender: 3}`` (agent 1 stops hearing
    agent 3 at 10 s; ``sender: 0`` is the leader, the receiver's pinning link). Each time is a whole
    number of integration steps, each link must exist, and the graph left after every failure
    must keep a spanning tree from the leader."""

    @property
    def ideal(self) -> bool:
        """Whether the channels are ideal (no message period): the paper's setting."""
        return self.period is None

    @property
    def faulty(self) -> bool:
        """Whether any fault is configured: messages (``period``) or link failures."""
        return self.period is not None or bool(self.failures)
