"""Cycle consistency over relative poses: for every triangle (i, j, k) of verified pairs, the loop
``T_i_k T_k_j T_j_i`` must be the identity. A wrong pair that passed its own verification (a
symmetric scene, a repeated texture) breaks every triangle it is in, while the right pairs around
it close; so the pair in the most broken and fewest closed triangles is dropped, and the count
is taken again, until every remaining triangle closes. Absolute-pose factors cannot carry this:
it is information of the pairwise registrations only (design notes, "the two constraints").

Convention: ``T_j_i`` maps points of camera i into camera j.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gmac_graph.geometry import invert, rotation_angle_deg

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CycleOptions:
    max_rot_deg: float = 6.0  # a triangle closes within this rotation ...
    max_trans_m: float = 0.15  # ... and this translation (plus ``trans_per_m`` of its size)
    trans_per_m: float = 0.03


@dataclass(frozen=True)
class CycleReport:
    kept: list[tuple[int, int]]
    dropped: dict[tuple[int, int], str]  # pair -> why
    triangles: int  # triangles checked (of the pairs first given)
    closed: int  # of them closed


def loop_error(T_j_i: FloatArray, T_k_j: FloatArray, T_i_k: FloatArray) -> tuple[float, float]:
    """Rotation (deg) and translation (m) of the loop ``T_i_k T_k_j T_j_i`` (identity when the
    three relative poses agree)."""
    L = T_i_k @ T_k_j @ T_j_i
    return rotation_angle_deg(L[:3, :3]), float(np.linalg.norm(L[:3, 3]))


def check_cycles(rel: dict[tuple[int, int], FloatArray], opt: CycleOptions | None = None) -> CycleReport:
    """``rel[(i, j)]`` with ``i < j`` is ``T_j_i``. Drops pairs until every triangle closes (see
    the module docstring); pairs in no triangle are kept unchecked."""
    opt = opt or CycleOptions()

    def T(a: int, b: int) -> FloatArray:  # T_b_a
        return rel[(a, b)] if a < b else invert(rel[(b, a)])

    alive = set(rel)
    dropped: dict[tuple[int, int], str] = {}
    nodes = sorted({c for e in rel for c in e})
    first_total = first_closed = -1
    while True:
        bad: dict[tuple[int, int], int] = {}
        good: dict[tuple[int, int], int] = {}
        worst: dict[tuple[int, int], str] = {}
        total = closed = 0
        for i, j, k in itertools.combinations(nodes, 3):
            tri = [(i, j), (j, k), (i, k)]
            if not all(e in alive for e in tri):
                continue
            total += 1
            rot, trans = loop_error(T(i, j), T(j, k), T(k, i))
            size = float(
                np.linalg.norm(T(i, j)[:3, 3])
                + np.linalg.norm(T(j, k)[:3, 3])
                + np.linalg.norm(T(k, i)[:3, 3])
            )
            ok = rot < opt.max_rot_deg and trans < opt.max_trans_m + opt.trans_per_m * size
            closed += int(ok)
            for e in tri:
                if ok:
                    good[e] = good.get(e, 0) + 1
                else:
                    bad[e] = bad.get(e, 0) + 1
                    worst.setdefault(
                        e,
                        f"loop through {k if e == (i, j) else i if e == (j, k) else j} "
                        f"off by {rot:.1f} deg / {trans * 1000:.0f} mm",
                    )
        if first_total < 0:
            first_total, first_closed = total, closed
        if not bad:
            break
        # the pair in the most broken and fewest closed triangles
        e = max(bad, key=lambda x: (bad[x] - good.get(x, 0), bad[x]))
        alive.discard(e)
        dropped[e] = worst[e]
    return CycleReport(kept=sorted(alive), dropped=dropped, triangles=first_total, closed=first_closed)
