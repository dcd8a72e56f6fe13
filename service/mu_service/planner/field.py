"""The μ field of a goal (or goal set) and its exactness certificate."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Field:
    """``log_mu[r, c] = log((mu - K1) / (K2 - K1))`` for every cell.

    ``u = (mu - K1)/(K2 - K1)`` is the probability that a random walk of the
    automaton started at the cell reaches the goal before it hits an obstacle or
    the border; it does not depend on K1 < K2.  ``log_mu`` is 0 on the goal
    cells, finite on every free cell connected to the goal, and -inf on blocked
    cells and cells not connected to the goal.

    ``residual`` is the exactness certificate: the maximum over free non-goal
    cells of |log((1 - k) * sum_j w_j u_j) - log u|, the sum over the cell's
    moves under the map's corner rule (weights 1/8 each for the paper's stencil)
    and k its absorption (0 without costs), i.e. how far the returned field is
    from satisfying its operator's equation, in relative terms.
    """

    log_mu: np.ndarray
    goals: tuple[tuple[int, int], ...]
    residual: float
    seconds: float
    method: str = "log-substitution"
    goal_mask: np.ndarray = field(repr=False, default=None)  # type: ignore[assignment]

    @property
    def nbytes(self) -> int:
        return int(self.log_mu.nbytes + (self.goal_mask.nbytes if self.goal_mask is not None else 0))

    def mu(self, k1: float = -1.0, k2: float = 1.0) -> np.ndarray:
        """The measure itself, ``K1 + (K2 - K1) * exp(log_mu)`` (underflows far away)."""
        with np.errstate(under="ignore"):
            return k1 + (k2 - k1) * np.exp(self.log_mu)

    def reachable(self, r: int, c: int) -> bool:
        return bool(np.isfinite(self.log_mu[r, c]))


__all__ = ["Field"]
