"""Occupancy grids of the world's floor, A* paths and geodesic distances on them.

A grid cell is `resolution` metres square; `occupied[i, j]` covers x in [x0 + i*res, x0 + (i+1)*res) and
y in [y0 + j*res, ...). Moves are 8-connected; costs are metres (diagonal = sqrt(2) * res), so A* paths
and geodesic distances are in metres.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

_NEIGHBOURS = [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)]


@dataclass
class OccupancyGrid:
    """`occupied` (nx, ny) bool; `origin` (x0, y0) metres of the cell (0, 0) corner; `resolution` m/cell."""

    occupied: np.ndarray
    origin: tuple[float, float]
    resolution: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

    def to_cell(self, xy: np.ndarray | tuple[float, float]) -> tuple[int, int]:
        """World (x, y) metres -> the (i, j) cell holding it, clipped into the grid."""
        i = int(math.floor((xy[0] - self.origin[0]) / self.resolution))
        j = int(math.floor((xy[1] - self.origin[1]) / self.resolution))
        return min(max(i, 0), self.shape[0] - 1), min(max(j, 0), self.shape[1] - 1)

    def to_world(self, cell: tuple[int, int]) -> np.ndarray:
        """The centre of a cell in world metres, shape (2,)."""
        return np.array(
            [self.origin[0] + (cell[0] + 0.5) * self.resolution, self.origin[1] + (cell[1] + 0.5) * self.resolution]
        )

    def inflated(self, radius_m: float) -> OccupancyGrid:
        """A copy with every occupied cell grown by a disk of `radius_m` (for planning a body's centre)."""
        r = int(math.ceil(radius_m / self.resolution))
        out = self.occupied.copy()
        nx, ny = self.shape
        for di in range(-r, r + 1):
            for dj in range(-r, r + 1):
                if di * di + dj * dj > r * r or (di == 0 and dj == 0):
                    continue
                src = self.occupied[max(0, -di) : nx - max(0, di), max(0, -dj) : ny - max(0, dj)]
                out[max(0, di) : nx - max(0, -di), max(0, dj) : ny - max(0, -dj)] |= src
        return OccupancyGrid(out, self.origin, self.resolution)

    def nearest_free(self, cell: tuple[int, int], max_radius: int = 30) -> tuple[int, int]:
        """The free cell nearest to `cell` (itself when free); raises when none within `max_radius`."""
        if not self.occupied[cell]:
            return cell
        best, best_d = None, math.inf
        i0, j0 = cell
        for r in range(1, max_radius + 1):
            for i in range(max(0, i0 - r), min(self.shape[0], i0 + r + 1)):
                for j in range(max(0, j0 - r), min(self.shape[1], j0 + r + 1)):
                    if not self.occupied[i, j]:
                        d = (i - i0) ** 2 + (j - j0) ** 2
                        if d < best_d:
                            best, best_d = (i, j), d
            if best is not None:
                return best
        raise ValueError(f"no free cell within {max_radius} cells of {cell}")

    def astar(self, start_xy, goal_xy) -> np.ndarray | None:
        """Shortest 8-connected path from start to goal (world metres), as (K, 2) cell centres.

        Occupied start/goal cells are moved to the nearest free cell. Returns None when unreachable.
        """
        start = self.nearest_free(self.to_cell(start_xy))
        goal = self.nearest_free(self.to_cell(goal_xy))
        res = self.resolution
        occ = self.occupied
        nx, ny = self.shape

        def h(c: tuple[int, int]) -> float:
            dx, dy = abs(c[0] - goal[0]), abs(c[1] - goal[1])
            return res * (max(dx, dy) + (math.sqrt(2) - 1) * min(dx, dy))

        g = {start: 0.0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        heap = [(h(start), 0.0, start)]
        closed: set[tuple[int, int]] = set()
        while heap:
            _, gc, cur = heapq.heappop(heap)
            if cur in closed:
                continue
            if cur == goal:
                cells = [cur]
                while cells[-1] in parent:
                    cells.append(parent[cells[-1]])
                return np.array([self.to_world(c) for c in reversed(cells)])
            closed.add(cur)
            for di, dj in _NEIGHBOURS:
                ni, nj = cur[0] + di, cur[1] + dj
                if not (0 <= ni < nx and 0 <= nj < ny) or occ[ni, nj]:
                    continue
                if di and dj and (occ[cur[0] + di, cur[1]] or occ[cur[0], cur[1] + dj]):
                    continue  # no corner cutting
                ng = gc + (res * math.sqrt(2) if di and dj else res)
                nb = (ni, nj)
                if ng < g.get(nb, math.inf):
                    g[nb] = ng
                    parent[nb] = cur
                    heapq.heappush(heap, (ng + h(nb), ng, nb))
        return None

    def distance_field(self, goal_xy) -> np.ndarray:
        """Geodesic distance (metres) from every cell to the goal's cell; inf where unreachable.

        Dijkstra over free cells; the goal cell is moved to the nearest free cell first.
        """
        goal = self.nearest_free(self.to_cell(goal_xy))
        dist = np.full(self.shape, np.inf)
        dist[goal] = 0.0
        heap = [(0.0, goal)]
        res = self.resolution
        occ = self.occupied
        nx, ny = self.shape
        diag = res * math.sqrt(2)
        while heap:
            d, cur = heapq.heappop(heap)
            if d > dist[cur]:
                continue
            for di, dj in _NEIGHBOURS:
                ni, nj = cur[0] + di, cur[1] + dj
                if not (0 <= ni < nx and 0 <= nj < ny) or occ[ni, nj]:
                    continue
                if di and dj and (occ[cur[0] + di, cur[1]] or occ[cur[0], cur[1] + dj]):
                    continue
                nd = d + (diag if di and dj else res)
                if nd < dist[ni, nj]:
                    dist[ni, nj] = nd
                    heapq.heappush(heap, (nd, (ni, nj)))
        return dist


def simplify_path(path: np.ndarray, step: float = 0.5) -> np.ndarray:
    """Resample a grid path to waypoints about `step` metres apart (first and last kept), shape (K, 2)."""
    if len(path) <= 2:
        return np.asarray(path, dtype=np.float64)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(math.ceil(s[-1] / step)) + 1)
    targets = np.linspace(0.0, s[-1], n)
    idx = np.searchsorted(s, targets).clip(0, len(path) - 1)
    return np.asarray(path, dtype=np.float64)[idx]
