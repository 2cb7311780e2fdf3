"""ASCII maps for the 2-D navigation tasks: parsing, world geometry, swept collisions, geodesics.

A map is rows of equal length: ``#`` wall, ``.`` free, ``S`` start, ``G`` goal (exactly one each).
Each character is a square of ``cell_size`` world units. The world's origin is the map's
bottom-left corner: character (row r, column c) covers x in [c, c+1] * cell_size and
y in [H-1-r, H-r] * cell_size, so y grows upwards as in a plot. Everything outside the map
counts as wall.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from scipy.sparse import csr_matrix

LAYOUT_DIR = Path(__file__).parent / "layouts"
_ALLOWED = set("#.SG")
# A moving point stops this far before a wall (relative to the map's size), so it is never
# inside one, even after its position is rounded to float32 in an observation.
_CONTACT_MARGIN = 1e-5


class LayoutError(ValueError):
    """A map string that cannot be used, with a message saying what is wrong and where."""


def parse_layout(text: str) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
    """Parse an ASCII map into (walls (H, W) bool, start (row, col), goal (row, col))."""
    rows = [line.rstrip("\r") for line in text.strip("\n").split("\n")]
    rows = [r for r in rows if r.strip() != ""]
    if not rows:
        raise LayoutError("the map is empty: expected rows of '#', '.', 'S' and 'G'")
    width = len(rows[0])
    for i, row in enumerate(rows, start=1):
        if len(row) != width:
            raise LayoutError(
                f"map row {i} has {len(row)} characters but row 1 has {width}: "
                "every row must have the same length"
            )
        bad = sorted(set(row) - _ALLOWED)
        if bad:
            raise LayoutError(
                f"map row {i} contains {''.join(bad)!r}: only '#' (wall), '.' (free), "
                "'S' (start) and 'G' (goal) are allowed"
            )
    grid = np.array([list(r) for r in rows])
    for mark, name in (("S", "start"), ("G", "goal")):
        count = int((grid == mark).sum())
        if count != 1:
            raise LayoutError(f"the map must have exactly one '{mark}' ({name}); found {count}")
    start = tuple(int(v) for v in np.argwhere(grid == "S")[0])
    goal = tuple(int(v) for v in np.argwhere(grid == "G")[0])
    return grid == "#", start, goal  # type: ignore[return-value]


def load_named_layout(name: str) -> str:
    path = LAYOUT_DIR / f"{name}.txt"
    if not path.exists():
        known = ", ".join(sorted(p.stem for p in LAYOUT_DIR.glob("*.txt")))
        raise LayoutError(f"no layout named {name!r}; known layouts: {known}")
    return path.read_text()


def _merge_wall_rectangles(walls: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Cover the wall cells with few rectangles (row0, row1, col0, col1), end-exclusive."""
    runs: dict[tuple[int, int], int] = {}  # (col0, col1) -> first row of the open rectangle
    rects = []
    height, width = walls.shape
    for r in range(height + 1):
        row_runs = set()
        if r < height:
            c = 0
            while c < width:
                if walls[r, c]:
                    c0 = c
                    while c < width and walls[r, c]:
                        c += 1
                    row_runs.add((c0, c))
                else:
                    c += 1
        for key in list(runs):
            if key not in row_runs:
                rects.append((runs.pop(key), r, key[0], key[1]))
        for key in row_runs:
            runs.setdefault(key, r)
    return rects


@dataclass
class World:
    """The geometry of a parsed map in world units: walls as boxes, collisions, geodesics."""

    walls: np.ndarray  # (H, W) bool
    cell_size: float
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    geodesic_subdivision: int = 2
    _fields: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    @classmethod
    def from_string(cls, text: str, cell_size: float = 1.0) -> World:
        if not cell_size > 0:
            raise LayoutError(f"cell_size must be positive, got {cell_size}")
        walls, start, goal = parse_layout(text)
        world = cls(walls=walls, cell_size=float(cell_size), start_cell=start, goal_cell=goal)
        if not np.isfinite(world.geodesic(world.start_position, world.goal_position)):
            raise LayoutError("the goal 'G' cannot be reached from the start 'S' on this map")
        return world

    # ----- coordinates -------------------------------------------------------------------------
    @property
    def height(self) -> int:
        return int(self.walls.shape[0])

    @property
    def width(self) -> int:
        return int(self.walls.shape[1])

    @property
    def extent(self) -> tuple[float, float]:
        """World size (x_max, y_max); the world spans [0, x_max] x [0, y_max]."""
        return self.width * self.cell_size, self.height * self.cell_size

    def cell_center(self, cell: tuple[int, int]) -> np.ndarray:
        r, c = cell
        return np.array([(c + 0.5) * self.cell_size, (self.height - r - 0.5) * self.cell_size])

    @property
    def start_position(self) -> np.ndarray:
        return self.cell_center(self.start_cell)

    @property
    def goal_position(self) -> np.ndarray:
        return self.cell_center(self.goal_cell)

    def cells_of(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the characters containing points (N, 2); clipped to the map."""
        cols = np.clip((points[:, 0] / self.cell_size).astype(int), 0, self.width - 1)
        rows = np.clip(self.height - 1 - (points[:, 1] / self.cell_size).astype(int), 0, self.height - 1)
        return rows, cols

    def is_free(self, points: np.ndarray) -> np.ndarray:
        points = np.atleast_2d(points)
        x_max, y_max = self.extent
        inside = (points[:, 0] > 0) & (points[:, 0] < x_max) & (points[:, 1] > 0) & (points[:, 1] < y_max)
        rows, cols = self.cells_of(points)
        return inside & ~self.walls[rows, cols]

    # ----- walls as boxes ----------------------------------------------------------------------
    @cached_property
    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Wall boxes (lo (B, 2), hi (B, 2)) in world units, including the outside of the map."""
        cs, (x_max, y_max) = self.cell_size, self.extent
        lo, hi = [], []
        for r0, r1, c0, c1 in _merge_wall_rectangles(self.walls):
            lo.append((c0 * cs, (self.height - r1) * cs))
            hi.append((c1 * cs, (self.height - r0) * cs))
        big = 1e3 * max(x_max, y_max, 1.0)
        lo += [(-big, -big), (x_max, -big), (-big, -big), (-big, y_max)]
        hi += [(0.0, big), (big, big), (big, 0.0), (big, big)]
        return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)

    def _first_hit(self, p: np.ndarray, d: np.ndarray) -> tuple[float, int]:
        """Earliest t in [0, 1] at which p + t d touches a wall box, and the blocked axis."""
        lo, hi = self.boxes
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - p) / d
            t2 = (hi - p) / d
        tmin = np.minimum(t1, t2)
        tmax = np.maximum(t1, t2)
        still = d == 0
        # a still axis hits only if the point lies strictly inside that slab; on a face it slides
        strictly_inside = (lo < p) & (p < hi)
        tmin = np.where(still, np.where(strictly_inside, -np.inf, np.inf), tmin)
        tmax = np.where(still, np.where(strictly_inside, np.inf, -np.inf), tmax)
        t_enter = tmin.max(axis=1)
        t_exit = tmax.min(axis=1)
        hit = (t_enter <= t_exit) & (t_exit >= 0) & (t_enter <= 1)
        if not hit.any():
            return np.inf, -1
        idx = np.flatnonzero(hit)
        k = idx[np.argmin(t_enter[idx])]
        return max(float(t_enter[k]), 0.0), int(np.argmax(tmin[k]))

    @cached_property
    def _margin(self) -> float:
        return _CONTACT_MARGIN * max(self.extent)

    def move(self, position: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Move a point by delta, stopping at walls and sliding along them; never passes through."""
        p = np.asarray(position, dtype=np.float64).copy()
        d = np.asarray(delta, dtype=np.float64).copy()
        for _ in range(3):
            norm = float(np.linalg.norm(d))
            if norm == 0.0:
                break
            t, axis = self._first_hit(p, d)
            if t >= 1.0:
                p += d
                break
            t_stop = max(t - self._margin / norm, 0.0)
            p += d * t_stop
            d *= 1.0 - t_stop
            d[axis] = 0.0  # slide along the wall that blocked us
        return p

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether the segments a[i] -> b (or b[i]) cross no wall. a: (N, 2); returns (N,) bool."""
        lo, hi = self.boxes
        a = np.atleast_2d(a)[:, None, :]  # (N, 1, 2)
        d = np.broadcast_to(np.atleast_2d(b), (a.shape[0], 2))[:, None, :] - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo[None] - a) / d
            t2 = (hi[None] - a) / d
        still = d == 0
        outside = (lo[None] >= a) | (hi[None] <= a)
        tmin = np.where(still, np.where(outside, np.inf, -np.inf), np.minimum(t1, t2))
        tmax = np.where(still, np.where(outside, -np.inf, np.inf), np.maximum(t1, t2))
        t_enter = tmin.max(axis=2)
        t_exit = tmax.min(axis=2)
        blocked = (t_enter <= t_exit) & (t_exit >= 0) & (t_enter <= 1)
        return ~blocked.any(axis=1)

    # ----- geodesic distance -------------------------------------------------------------------
    @cached_property
    def _graph(self) -> tuple[np.ndarray, np.ndarray, csr_matrix]:
        """Nodes at sub-cell centres of free cells, 16-connected by wall-free straight edges."""
        # scipy here, not at the top: it is 0.8 s of import, and everything that lists or checks
        # the envs (the CLI's choices, `import envs`) needs no distance field
        from scipy.sparse import csr_matrix

        k = self.geodesic_subdivision
        free = np.repeat(np.repeat(~self.walls, k, axis=0), k, axis=1)
        sub = self.cell_size / k
        index = -np.ones(free.shape, dtype=np.int64)
        rc = np.argwhere(free)
        index[rc[:, 0], rc[:, 1]] = np.arange(len(rc))
        xy = np.stack([(rc[:, 1] + 0.5) * sub, (free.shape[0] - rc[:, 0] - 0.5) * sub], axis=1)
        offsets = [(dr, dc) for dr in range(-2, 3) for dc in range(-2, 3)
                   if (dr, dc) != (0, 0) and np.gcd(abs(dr), abs(dc)) == 1]
        src, dst = [], []
        for dr, dc in offsets:
            r2, c2 = rc[:, 0] + dr, rc[:, 1] + dc
            ok = (r2 >= 0) & (r2 < free.shape[0]) & (c2 >= 0) & (c2 < free.shape[1])
            ok[ok] = free[r2[ok], c2[ok]]
            i = np.flatnonzero(ok)
            j = index[r2[ok], c2[ok]]
            if abs(dr) + abs(dc) > 1 and len(i):  # non-axis edges must not cut a wall corner
                clear = self.line_of_sight(xy[i], xy[j])
                i, j = i[clear], j[clear]
            src.append(i)
            dst.append(j)
        src_a, dst_a = np.concatenate(src), np.concatenate(dst)
        weights = np.linalg.norm(xy[src_a] - xy[dst_a], axis=1)
        graph = csr_matrix((weights, (src_a, dst_a)), shape=(len(rc), len(rc)))
        return index, xy, graph

    def _near_nodes(self, points: np.ndarray) -> np.ndarray:
        """Graph nodes each point sees for sure: its own sub-cell and the 4 free neighbours. (N, 5)."""
        index, _, _ = self._graph
        k = self.geodesic_subdivision
        sub = self.cell_size / k
        rows = index.shape[0] - 1 - np.floor(points[:, 1] / sub).astype(int)
        cols = np.floor(points[:, 0] / sub).astype(int)
        out = []
        for dr, dc in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
            r = np.clip(rows + dr, 0, index.shape[0] - 1)
            c = np.clip(cols + dc, 0, index.shape[1] - 1)
            out.append(index[r, c])
        return np.stack(out, axis=1)

    def _field(self, node: int) -> np.ndarray:
        if node not in self._fields:
            if len(self._fields) > 256:
                self._fields.pop(next(iter(self._fields)))
            from scipy.sparse.csgraph import dijkstra  # see _graph: imported when first needed

            self._fields[node] = dijkstra(self._graph[2], directed=False, indices=node)
        return self._fields[node]

    def geodesics(self, points: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Shortest wall-avoiding path length from each point (N, 2) to goal (2,). (N,)."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        _, xy, _ = self._graph
        out = np.linalg.norm(points - goal, axis=1)
        visible = self.line_of_sight(points, goal)
        if visible.all():
            return out
        hidden = ~visible
        p = points[hidden]
        p_nodes = self._near_nodes(p)  # (M, 5)
        best = np.full(len(p), np.inf)
        for g_node in self._near_nodes(goal[None])[0]:
            if g_node < 0:
                continue
            dist_field = self._field(int(g_node))
            via = np.where(p_nodes >= 0, dist_field[np.maximum(p_nodes, 0)], np.inf)
            via = via + np.linalg.norm(xy[np.maximum(p_nodes, 0)] - p[:, None, :], axis=2)
            best = np.minimum(best, via.min(axis=1) + np.linalg.norm(xy[g_node] - goal))
        out[hidden] = best
        return out

    def geodesic(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(self.geodesics(np.asarray(a)[None], np.asarray(b))[0])
