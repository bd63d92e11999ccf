"""Evaluation metrics: VLN-CE's NE, OS, SR, SPL, nDTW, SDTW and QUARD success tables.

VLN-CE definitions (success distance 3.0 m, strict `<`): NE = geodesic distance from the final position to
the goal; SR = the agent called stop and NE < 3; OS = the geodesic distance fell below 3 at some step;
SPL = S * L0 / max(L0, P), L0 the start-goal geodesic distance, P the length actually travelled;
nDTW = exp(-DTW(path, reference) / (len(reference) * 3.0)) with exact DTW over Euclidean point distances;
SDTW = S * nDTW. Paths are (K, 2) or (K, 3) arrays in metres; geodesic distances come from any callable
xy -> metres, e.g. `GeodesicField` on an occupancy grid.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np

SUCCESS_DISTANCE_M = 3.0
QUARD_ORDER = (("distinguish", "Distinguish"), ("go_to", "Go to"), ("go_avoid", "Go avoid"),
               ("go_through", "Go through"), ("crawl", "Crawl"), ("unload", "Unload"))


class GeodesicField:
    """Geodesic distance to a fixed goal on an `OccupancyGrid` (metres; Dijkstra once, lookups after).

    A query point inside an occupied cell takes the distance of the nearest free cell; a point in a region
    cut off from the goal gets `inf`.
    """

    def __init__(self, grid, goal_xy):
        self.grid = grid
        self.goal_xy = np.asarray(goal_xy, dtype=np.float64)
        self.field = grid.distance_field(self.goal_xy)

    def __call__(self, xy) -> float:
        cell = self.grid.nearest_free(self.grid.to_cell(xy))
        return float(self.field[cell])


def path_length(path: np.ndarray) -> float:
    """Total length of a polyline (metres)."""
    p = np.asarray(path, dtype=np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Exact dynamic time warping cost between point sequences a (n, d) and b (m, d), Euclidean cost.

    D[i, j] = c(a_i, b_j) + min(D[i-1, j], D[i, j-1], D[i-1, j-1]); evaluated by anti-diagonals so each
    diagonal is one vectorised numpy step (O(n m) work, O(n + m) Python iterations).
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or len(a) == 0 or len(b) == 0 or a.shape[1] != b.shape[1]:
        raise ValueError(f"dtw_distance needs two non-empty (K, d) arrays of equal d, got {a.shape} and {b.shape}")
    n, m = len(a), len(b)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    for k in range(2, n + m + 1):  # k = i + j over 1-based indices
        i = np.arange(max(1, k - m), min(n, k - 1) + 1)
        j = k - i
        best = np.minimum(np.minimum(acc[i - 1, j], acc[i, j - 1]), acc[i - 1, j - 1])
        acc[i, j] = cost[i - 1, j - 1] + best
    return float(acc[n, m])


def ndtw(path: np.ndarray, reference: np.ndarray, success_distance: float = SUCCESS_DISTANCE_M) -> float:
    """Normalised DTW in (0, 1]: exp(-DTW / (len(reference) * success_distance))."""
    return float(np.exp(-dtw_distance(path, reference) / (len(reference) * success_distance)))


def resample_path(path: np.ndarray, spacing: float = 0.25) -> np.ndarray:
    """Points every `spacing` metres along a polyline (ends kept): VLN-CE's 0.25 m step for DTW parity."""
    p = np.asarray(path, dtype=np.float64)
    if len(p) < 2:
        return p.copy()
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    if s[-1] == 0.0:
        return p[:1].copy()
    targets = np.append(np.arange(0.0, s[-1], spacing), s[-1])
    return np.stack([np.interp(targets, s, p[:, k]) for k in range(p.shape[1])], axis=1)


def vln_episode_metrics(
    path: np.ndarray,
    reference: np.ndarray,
    geodesic: Callable[[np.ndarray], float],
    called_stop: bool,
    success_distance: float = SUCCESS_DISTANCE_M,
    dtw_spacing: float | None = 0.25,
) -> dict[str, float]:
    """NE, OS, SR, SPL, nDTW, SDTW of one episode.

    path: the agent's positions (K, 2), start first; reference: the reference path (R, 2), start to goal;
    geodesic: xy -> geodesic distance to the goal (m); called_stop: the episode ended by the `stop` action.
    `dtw_spacing` resamples both paths before DTW (None: use them as given).
    """
    path = np.asarray(path, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if len(path) == 0 or len(reference) == 0:
        raise ValueError("vln_episode_metrics needs a non-empty path and reference")
    distances = np.array([geodesic(p) for p in path])
    ne = float(distances[-1])
    success = float(called_stop and ne < success_distance)
    oracle = float(np.any(distances < success_distance))
    l0 = float(geodesic(path[0]))
    travelled = path_length(path)
    spl = success * l0 / max(l0, travelled) if max(l0, travelled) > 0 else success
    p, r = (resample_path(path, dtw_spacing), resample_path(reference, dtw_spacing)) if dtw_spacing else (path, reference)
    n = ndtw(p, r, success_distance)
    return {"NE": ne, "OS": oracle, "SR": success, "SPL": float(spl), "nDTW": n, "SDTW": success * n}


def aggregate_vln(episodes: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Mean of each metric over episodes (rates as fractions, NE in metres)."""
    rows = list(episodes)
    if not rows:
        raise ValueError("aggregate_vln needs at least one episode")
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def quard_success_table(results: Iterable[tuple[str, bool]]) -> dict[str, float]:
    """Success rate per QUARD task and their average (over the tasks present), paper's column order.

    results: (task, success) pairs. Returns {"Distinguish": rate, ..., "Average": mean of the task rates}.
    """
    by_task: dict[str, list[bool]] = {}
    valid = {t for t, _ in QUARD_ORDER}
    for task, ok in results:
        if task not in valid:
            raise ValueError(f"unknown QUARD task {task!r}; valid tasks: {', '.join(t for t, _ in QUARD_ORDER)}")
        by_task.setdefault(task, []).append(bool(ok))
    table = {label: float(np.mean(by_task[t])) for t, label in QUARD_ORDER if t in by_task}
    if table:
        table["Average"] = float(np.mean(list(table.values())))
    return table


def average_rate_standard_error(rates_and_counts: Iterable[tuple[float, float]]) -> float:
    """Standard error of the mean of T task success rates (a fraction, as `quard_success_table`'s Average),
    each task's n episodes taken as independent Bernoulli draws: sqrt(sum_t q_t (1 - q_t) / (n_t + 2)) / T with
    q_t = (p_t n_t + 1) / (n_t + 2), Agresti and Caffo's one success and one failure added, so that a task at
    0 or 1 of few episodes still counts its uncertainty (the plain p (1 - p) / n would give it none)."""
    pairs = list(rates_and_counts)
    if not pairs or any(n <= 0 for _, n in pairs):
        raise ValueError(f"average_rate_standard_error: expected (rate, episodes > 0) pairs, got {pairs}")
    variance = 0.0
    for rate, n in pairs:
        q = (rate * n + 1.0) / (n + 2.0)
        variance += q * (1.0 - q) / (n + 2.0)
    return float(np.sqrt(variance) / len(pairs))


Z_95 = 1.96  # standard errors of a two-sided 95% normal interval


def difference_interval(a: float, se_a: float, b: float, se_b: float, z: float = Z_95) -> tuple[float, float]:
    """a - b and the half-width of its interval (z standard errors; 1.96: 95%), a and b independent."""
    return a - b, z * float(np.hypot(se_a, se_b))


def interval_text(diff: float, half: float) -> str:
    """A difference of rates and its half-width (fractions) -> "95% interval -1.1 to +9.1" (points)."""
    return f"95% interval {100 * (diff - half):+.1f} to {100 * (diff + half):+.1f}"


def format_quard_table(table: Mapping[str, float]) -> str:
    """A one-row markdown table of `quard_success_table`'s output, rates with 2 decimals."""
    head = "| " + " | ".join(table) + " |"
    sep = "|" + "---|" * len(table)
    row = "| " + " | ".join(f"{v:.2f}" for v in table.values()) + " |"
    return "\n".join([head, sep, row])
