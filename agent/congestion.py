"""The congestion metric of the paper's Algorithm 2, with its gaps filled; pure functions.

For the current path and the path through each lattice successor of the robot's state,

    C = k_c · C_collision + k_g · C_goal + k_n · C_neighbor

Choices where the paper is vague (each a field of :class:`CongestionParams`):

- *Time horizon.* Paths are compared with neighbours' predicted motion ``p_j + v_j τ`` for τ in ``[0, horizon]``
  sampled every ``step`` seconds, the candidate's own position taken from its timed poses at full speed.
- *C_collision: "for each neighbor lying in the path, add a positive value".* A neighbour conflicts with a
  candidate when its predicted disk comes within ``R_i + R_j + collision_buffer`` of the candidate's position at
  the same τ. Each conflicting neighbour adds ``1 + (1 - τ_first / horizon)``: a conflict sooner costs more (up to
  2), one at the end of the horizon costs 1.
- *C_goal: "the increase in the path length due to replanning".* The candidate's travel time to the goal minus the
  best candidate's, in seconds (at v_max = 1 m/s, metres).
- *C_neighbor = 1 / (t · ‖p_i − p_j‖) for neighbours within 5 R_i.* Evaluated along the candidate: for each
  neighbour, the largest ``1 / (max(τ, min_time) · d_j(τ))`` over samples with ``d_j(τ) ≤ crowd_factor · R_i``,
  summed over neighbours; ``min_time`` keeps the term finite at τ = 0.
- *Hysteresis.* The robot leaves its current path only for a candidate cheaper by more than ``hysteresis``, so it
  does not flip between near-equal paths every period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voronav.agent.neighbours import Neighbours


@dataclass(frozen=True)
class CongestionParams:
    """Weights and the choices documented in the module docstring."""

    k_c: float = 1.0
    k_g: float = 2.0
    k_n: float = 1.0
    horizon: float = 5.0
    step: float = 0.25
    collision_buffer: float = 0.1
    crowd_factor: float = 5.0
    min_time: float = 0.5
    hysteresis: float = 0.3


def sample_times(params: CongestionParams) -> np.ndarray:
    """The τ samples every candidate is evaluated at."""
    return np.arange(0.0, params.horizon + 1e-9, params.step)


def positions_at(times: np.ndarray, path_t: np.ndarray, path_x: np.ndarray, path_y: np.ndarray,
                 t0: float = 0.0) -> np.ndarray:
    """(m, 2) positions along a timed path at times ``t0 + τ`` (held at the path's end after it)."""
    tq = t0 + times
    return np.stack([np.interp(tq, path_t, path_x), np.interp(tq, path_t, path_y)], axis=1)


def congestion_terms(candidates_xy: np.ndarray, total_times: np.ndarray, my_radius: float, nb: Neighbours,
                     params: CongestionParams) -> np.ndarray:
    """(n, 4) array: C, C_collision, C_goal, C_neighbor for n candidates sampled at ``sample_times(params)``.

    ``candidates_xy`` is (n, m, 2): each candidate's positions at the m sample times; ``total_times`` (n,) each
    candidate's travel time to the goal.
    """
    n, m, _ = candidates_xy.shape
    taus = sample_times(params)[:m]
    c_goal = total_times - np.min(total_times)
    c_goal = np.where(np.isfinite(c_goal), c_goal, np.inf)  # a candidate with no path: never chosen
    c_col = np.zeros(n)
    c_nb = np.zeros(n)
    if len(nb):
        pred = nb.p[:, None, :] + nb.v[:, None, :] * taus[None, :, None]  # (k, m, 2)
        # (n, k, m): |candidate - prediction|, as np.linalg.norm(axis=3) computes it (dx² + dy², its sqrt)
        dx = candidates_xy[:, None, :, 0] - pred[None, :, :, 0]
        dy = candidates_xy[:, None, :, 1] - pred[None, :, :, 1]
        d = np.sqrt(dx * dx + dy * dy)
        reach = (my_radius + nb.r + params.collision_buffer)[None, :, None]
        hit = d < reach
        any_hit = hit.any(axis=2)  # (n, k)
        first = np.where(any_hit, np.argmax(hit, axis=2), m - 1)
        value = 1.0 + (1.0 - taus[first] / max(params.horizon, 1e-9))
        c_col = np.where(any_hit, value, 0.0).sum(axis=1)
        crowd = d <= params.crowd_factor * my_radius
        inv = 1.0 / (np.maximum(taus, params.min_time)[None, None, :] * np.maximum(d, 1e-3))
        c_nb = np.where(crowd, inv, 0.0).max(axis=2).sum(axis=1)
    total = params.k_c * c_col + params.k_g * c_goal + params.k_n * c_nb
    return np.stack([total, c_col, c_goal, c_nb], axis=1)


def choose(costs: np.ndarray, current: int | None, hysteresis: float) -> int:
    """Index of the argmin candidate, keeping ``current`` unless another beats it by more than ``hysteresis``."""
    best = int(np.argmin(costs))
    if current is None or not np.isfinite(costs[current]):
        return best
    return best if costs[best] < costs[current] - hysteresis else current
