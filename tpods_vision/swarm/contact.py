"""Module-module contact, leaving the table, and the guidance keep-out.

Each module's footprint is its 0.10 m cube's square (module_config ``module.edge_m``)
at its planar pose. Two squares touch when no separating axis exists among their four
edge normals (separating-axis theorem, exact for convex polygons); a module leaves
the table when a footprint corner is beyond the table's edge. Events are intervals
(start and end time) per pair.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tpods_vision.geometry import rot2


def footprint(pose: np.ndarray, edge_m: float) -> np.ndarray:
    """Corners (4, 2) of a module's square footprint at pose (x, y, psi)."""
    h = 0.5 * edge_m
    sq = np.array([[h, h], [-h, h], [-h, -h], [h, -h]])
    return sq @ rot2(float(pose[2])).T + np.asarray(pose[:2], dtype=float)


def squares_touch(a: np.ndarray, b: np.ndarray, edge_m: float) -> bool:
    """Whether the footprints of poses ``a`` and ``b`` (x, y, psi) overlap or touch."""
    ca, cb = footprint(a, edge_m), footprint(b, edge_m)
    for psi in (float(a[2]), float(b[2])):
        for ax in (np.array([np.cos(psi), np.sin(psi)]), np.array([-np.sin(psi), np.cos(psi)])):
            pa, pb = ca @ ax, cb @ ax
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def off_table(pose: np.ndarray, edge_m: float, table_m: float) -> bool:
    """Whether a footprint corner is beyond the square table's edge (half ``table_m``)."""
    return bool(np.any(np.abs(footprint(pose, edge_m)) > 0.5 * table_m))


@dataclass
class ContactEvent:
    """One contact interval: modules ``a``, ``b`` (``b = -1``: ``a`` left the table)."""

    kind: str               # "contact" or "off_table"
    a: int
    b: int
    t_start: float
    t_end: float | None = None
    planned: bool = False

    def as_dict(self, names: list[str]) -> dict:
        return {"kind": self.kind, "a": names[self.a],
                "b": names[self.b] if self.b >= 0 else None, "t_start": self.t_start,
                "t_end": self.t_end, "planned": self.planned}


@dataclass
class ContactMonitor:
    """Detects contact and table-edge intervals from the true states at each call.

    ``planned(i, j, t)`` says whether a contact between i and j at t is planned (a
    dock); the pair pre-filter is the circumscribed-circle distance edge * sqrt(2).
    """

    edge_m: float
    table_m: float
    planned: callable = lambda i, j, t: False
    events: list[ContactEvent] = field(default_factory=list)
    _open: dict = field(default_factory=dict)

    def check(self, t: float, states: np.ndarray) -> None:
        s = np.asarray(states)
        d = np.hypot(s[:, None, 0] - s[None, :, 0], s[:, None, 1] - s[None, :, 1])
        near = d <= self.edge_m * np.sqrt(2.0) + 1e-12
        now = set()
        ii, jj = np.nonzero(np.triu(near, 1))
        for i, j in zip(ii.tolist(), jj.tolist(), strict=True):
            if squares_touch(s[i], s[j], self.edge_m):
                now.add((i, j))
        lim = 0.5 * self.table_m - 0.5 * self.edge_m      # quick test before the corners
        edge = np.flatnonzero((np.abs(s[:, 0]) > lim) | (np.abs(s[:, 1]) > lim))
        for i in edge.tolist():
            if off_table(s[i], self.edge_m, self.table_m):
                now.add((i, -1))
        for key in now:
            if key not in self._open:
                ev = ContactEvent("contact" if key[1] >= 0 else "off_table", key[0], key[1],
                                  t, planned=key[1] >= 0 and bool(
                                      self.planned(key[0], key[1], t)))
                self._open[key] = ev
                self.events.append(ev)
        for key in list(self._open):
            if key not in now:
                self._open.pop(key).t_end = t

    def check_many(self, ts, states_seq: np.ndarray) -> None:
        """:meth:`check` at each time ``ts[j]`` with states ``states_seq[j]`` (m, N, 6),
        the same events: a step is checked exactly when an interval is open or its
        vectorised pre-test (a pair within the circumscribed-circle distance plus a
        margin, or a module near the table's edge) finds something; on the others
        :meth:`check` would find nothing to open or close."""
        S = np.asarray(states_seq)
        if S.shape[0] == 0:
            return
        n = S.shape[1]
        d = np.hypot(S[:, :, None, 0] - S[:, None, :, 0], S[:, :, None, 1] - S[:, None, :, 1])
        d[:, np.arange(n), np.arange(n)] = np.inf
        busy = np.any(d <= self.edge_m * np.sqrt(2.0) + 1e-9, axis=(1, 2))
        lim = 0.5 * self.table_m - 0.5 * self.edge_m - 1e-9
        busy |= np.any((np.abs(S[:, :, 0]) > lim) | (np.abs(S[:, :, 1]) > lim), axis=1)
        j = 0
        m = S.shape[0]
        while j < m:
            if not self._open:
                nxt = np.flatnonzero(busy[j:])
                if nxt.size == 0:
                    return
                j += int(nxt[0])
            self.check(ts[j], S[j])
            j += 1

    def counts(self) -> dict[str, int]:
        c = [e for e in self.events if e.kind == "contact"]
        return {"contacts": len(c), "unplanned_contacts": sum(not e.planned for e in c),
                "off_table": sum(e.kind == "off_table" for e in self.events)}


def keepout_setpoint(sp: np.ndarray, here: np.ndarray, obstacles: list[np.ndarray],
                     keepout_m: float) -> np.ndarray:
    """Guidance keep-out: the set point (x, y, psi) moved so that its position is at
    least ``keepout_m`` from every obstacle position (2,) in the same frame.

    A set point inside an obstacle's circle is pushed radially out to the circle. While
    the module itself (``here``, its position) is inside a circle, the set point is its
    own position pushed out to that circle (it backs away before it goes on). Three
    passes resolve set points near more than one obstacle (circles that overlap can
    leave a point inside one; the runner's goals are validated apart).
    """
    out = np.asarray(sp, dtype=float).copy()
    here = np.asarray(here, dtype=float)[:2]
    if keepout_m <= 0 or len(obstacles) == 0:
        return out
    O = np.asarray(obstacles, dtype=float).reshape(-1, 2)
    # the common case at once (the same hypot of the same differences): neither the
    # module nor its set point inside any circle -> the set point unchanged
    dh, ds = here - O, out[:2] - O
    if np.all(np.hypot(dh[:, 0], dh[:, 1]) >= keepout_m) and \
            np.all(np.hypot(ds[:, 0], ds[:, 1]) >= keepout_m - 1e-12):
        return out
    obstacles = list(O)
    for o in obstacles:
        d = here - o
        n = float(np.hypot(*d))
        if n < keepout_m:       # inside: back away first
            u = d / n if n > 1e-9 else np.array([1.0, 0.0])
            out[:2] = o + keepout_m * u
            break
    for _ in range(3):
        moved = False
        for o in obstacles:
            d = out[:2] - o
            n = float(np.hypot(*d))
            if n < keepout_m - 1e-12:
                u = d / n if n > 1e-9 else np.array([1.0, 0.0])
                out[:2] = o + keepout_m * u
                moved = True
        if not moved:
            break
    return out
