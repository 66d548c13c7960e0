"""Channel model of one directed link of the emulated network: delay, loss, duplication (eq. 7).

Each message offered to a link (sender j -> receiver i) at time t is

1. lost with the Gilbert-Elliott two-state burst model when configured: the link's state
   moves good -> bad with probability p_gb and bad -> good with p_bg per message, then the
   message is lost with ``loss_good`` or ``loss_bad`` of the new state (stationary loss
   pi_B loss_bad + (1 - pi_B) loss_good, pi_B = p_gb / (p_gb + p_bg); mean burst 1 / p_bg);
2. else lost independently with the Bernoulli probability ``loss``;
3. else delayed by d in [0, d̄] (eq. 7): uniform, fixed at d̄, or the next value of a trace
   (used cyclically; trace values above d̄ are dropped, as in the batch simulator, since they
   would break (7));
4. and with probability ``duplicate`` delivered a second time, with its own delay.

Reordering: independent delays reorder messages naturally (``reorder=True``, the paper's model
of a time-varying delay per message). With ``reorder=False`` a link is FIFO: a delivery is never
scheduled before the link's previous one; since that one is at most t_prev + d̄ < t + d̄, the
bound (7) still holds.

Topology gating is not here: the router asks `companion.topology.Schedule` whether the edge is
active at the delivery time (eq. 18 uses N_i(t) at the time the value is used). Pure core: state
in, state out, randomness from the `numpy.random.Generator` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.arrays import frozen_array

if TYPE_CHECKING:
    from companion.config import NetworkConfig

__all__ = ["Decision", "GilbertElliott", "Impairments", "LinkState", "decide"]

DelayModel = Literal["uniform", "fixed", "trace"]


@dataclass(frozen=True, slots=True)
class GilbertElliott:
    """Two-state burst-loss channel; transition and loss probabilities per message."""

    p_good_to_bad: float
    p_bad_to_good: float
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {p!r}")

    @property
    def stationary_bad(self) -> float:
        """pi_B, the long-run fraction of messages sent in the bad state."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return 0.5 if total == 0 else self.p_good_to_bad / total

    @property
    def mean_loss(self) -> float:
        pi_b = self.stationary_bad
        return pi_b * self.loss_bad + (1.0 - pi_b) * self.loss_good


@dataclass(frozen=True, slots=True, eq=False)
class Impairments:
    """The impairments every link of the emulated network applies (one model, per-link state)."""

    delay_max_s: float  # d̄
    delay_model: DelayModel = "uniform"
    trace_s: NDArray[np.float64] | None = None  # (K,) delays, s (delay_model = "trace")
    loss: float = 0.0  # Bernoulli
    burst: GilbertElliott | None = None
    duplicate: float = 0.0
    reorder: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.delay_max_s) and self.delay_max_s >= 0):
            raise ValueError(f"delay_max_s: expected a finite value >= 0, got {self.delay_max_s}")
        if self.delay_model not in ("uniform", "fixed", "trace"):
            raise ValueError(
                f"delay_model: expected uniform, fixed or trace, got {self.delay_model!r}"
            )
        for name in ("loss", "duplicate"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}: expected a probability in [0, 1], got {p!r}")
        if self.delay_model == "trace":
            if self.trace_s is None:
                raise ValueError("trace_s: the trace delay model needs the trace's delays")
            trace = frozen_array(self.trace_s, (None,))
            if trace.size == 0 or not np.isfinite(trace).all() or (trace < 0).any():
                raise ValueError("trace_s: expected a non-empty list of finite delays >= 0")
            object.__setattr__(self, "trace_s", trace)

    @classmethod
    def from_config(cls, net: NetworkConfig, trace_s: ArrayLike | None = None) -> Impairments:
        """The model a scenario's ``[network]`` section describes (the trace read by the shell)."""
        burst = GilbertElliott(*net.burst_loss) if net.burst_loss is not None else None
        return cls(
            delay_max_s=net.delay_max_s,
            delay_model=net.delay_model,
            trace_s=None if trace_s is None else np.asarray(trace_s, dtype=np.float64),
            loss=net.loss,
            burst=burst,
            duplicate=net.duplicate,
            reorder=net.reorder,
        )

    @property
    def expected_loss(self) -> float:
        """Long-run fraction of messages lost (burst then Bernoulli, independent)."""
        burst = self.burst.mean_loss if self.burst is not None else 0.0
        return 1.0 - (1.0 - burst) * (1.0 - self.loss)


@dataclass(frozen=True, slots=True)
class LinkState:
    """What one directed link remembers between messages."""

    bad: bool = False  # Gilbert-Elliott state
    trace_pos: int = 0  # next trace index
    last_delivery: float = -math.inf  # s, for FIFO links (reorder = False)


@dataclass(frozen=True, slots=True)
class Decision:
    """The fate of one message on one link: delivery times (empty when dropped)."""

    times: tuple[float, ...]  # s, shared clock, ascending; two for a duplicated message
    reason: str | None  # why it was dropped: "loss", "burst_loss", "beyond_d_bar"
    state: LinkState  # the link's state after this message

    @property
    def delivered(self) -> bool:
        return bool(self.times)


def _delay(model: Impairments, pos: int, rng: np.random.Generator) -> tuple[float, int]:
    """One delay draw (s) and the next trace position."""
    if model.delay_model == "fixed":
        return model.delay_max_s, pos
    if model.delay_model == "trace":
        trace = model.trace_s
        assert trace is not None  # checked in Impairments.__post_init__
        return float(trace[pos % trace.size]), (pos + 1) % trace.size
    if model.delay_max_s == 0.0:
        return 0.0, pos  # no draw: a zero-delay link is deterministic
    return model.delay_max_s * float(rng.random()), pos


def decide(model: Impairments, state: LinkState, t: float, rng: np.random.Generator) -> Decision:
    """What happens to a message offered to a link at time t (s): when it arrives, if at all.

    Draws from `rng` in a fixed order (burst transition and loss, Bernoulli loss, delay,
    duplication, duplicate's delay), so one seed gives one sequence of decisions.
    """
    bad, pos, last = state.bad, state.trace_pos, state.last_delivery
    if model.burst is not None:
        g = model.burst
        bad = bool(rng.random() >= g.p_bad_to_good) if bad else bool(rng.random() < g.p_good_to_bad)
        if rng.random() < (g.loss_bad if bad else g.loss_good):
            return Decision((), "burst_loss", LinkState(bad, pos, last))
    if model.loss > 0 and rng.random() < model.loss:
        return Decision((), "loss", LinkState(bad, pos, last))

    d, pos = _delay(model, pos, rng)
    if d > model.delay_max_s:
        return Decision((), "beyond_d_bar", LinkState(bad, pos, last))
    first = t + d if model.reorder else max(t + d, last)
    if model.duplicate > 0 and rng.random() < model.duplicate:
        d2, pos = _delay(model, pos, rng)
        if d2 <= model.delay_max_s:
            # A FIFO link delivers the copy after the original; otherwise it may overtake it.
            second = t + d2 if model.reorder else max(t + d2, first)
            times = (first, second) if second >= first else (second, first)
            return Decision(times, None, LinkState(bad, pos, max(last, times[1])))
    return Decision((first,), None, LinkState(bad, pos, max(last, first)))
