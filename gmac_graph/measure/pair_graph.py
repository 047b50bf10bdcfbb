"""The pair graph holds together: its weakest cut, measured and reinforced.

The association bounds the pairs per camera by covisibility (for speed). On its own that can leave a
cluster of cameras tied to the rest by a few weak pairs (measured: three neighbouring cameras of an
inward rig of 8 kept 54-56 mm of their prior's error as a group, each right relative to the others).
:func:`weakest_cut` finds the global minimum cut of the graph whose edge weights are the chosen
pairs' overlaps (Stoer and Wagner); :func:`reinforce` adds, across every cut weaker than half of the
median camera's own (the sum of its pairs' overlaps: what one camera is tied by), the best
overlapping pair not yet chosen, until no such cut is left or no pair crosses it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Pair = tuple[int, int]


def weakest_cut(W: FloatArray) -> tuple[float, set[int]]:
    """The global minimum cut of the symmetric weight matrix ``W`` (n, n): its weight and one side
    (Stoer-Wagner, O(n^3)). A graph of one node has no cut: (inf, set())."""
    n = len(W)
    if n < 2:
        return float("inf"), set()
    w = np.array(W, dtype=np.float64)
    groups: list[set[int]] = [{c} for c in range(n)]
    alive = list(range(n))
    best, best_side = float("inf"), set()
    while len(alive) > 1:
        score = w[alive[0], :].copy()  # each node's weight to the growing set
        rest = set(alive[1:])
        prev = last = alive[0]
        while rest:
            nxt = max(rest, key=lambda c: (score[c], -c))
            rest.discard(nxt)
            prev, last = last, nxt
            score += w[nxt, :]
        # the cut of the phase: the last node against all the others
        cut = float(sum(w[last, c] for c in alive if c != last))
        if cut < best:
            best, best_side = cut, set(groups[last])
        # merge last into prev
        groups[prev] |= groups[last]
        w[prev, :] += w[last, :]
        w[:, prev] += w[:, last]
        w[prev, prev] = 0.0
        alive.remove(last)
    return best, best_side


def _weights(chosen: set[Pair], cov: dict[Pair, float], n: int) -> FloatArray:
    W = np.zeros((n, n))
    for i, j in chosen:
        o = max(cov.get((i, j), 0.0), cov.get((j, i), 0.0))
        W[i, j] = W[j, i] = max(W[i, j], o)
    return W


def reinforce(chosen: set[Pair], cov: dict[Pair, float], n: int, min_overlap: float) -> list[Pair]:
    """Pairs (ordered, both directions where they overlap) to add to ``chosen`` so that no cut of
    the pair graph weighs less than half of the median camera's weighted degree (see the module
    docstring). A cut no candidate pair crosses (a camera that overlaps nobody else) is left as it
    is and the next weakest is looked at."""
    W = _weights(chosen, cov, n)
    degree = W.sum(axis=1)
    linked = degree > 0
    if linked.sum() < 3:
        return []
    need = 0.5 * float(np.median(degree[linked]))
    added: list[Pair] = []
    virtual = np.zeros((n, n))  # weight given to cuts that no pair can strengthen
    for _ in range(2 * n):
        cut, side = weakest_cut((W + virtual)[np.ix_(linked, linked)])
        idx = np.flatnonzero(linked)
        side = {int(idx[k]) for k in side}
        if cut >= need or not side:
            break
        other = {int(c) for c in idx} - side
        cand = [
            (max(cov.get((i, j), 0.0), cov.get((j, i), 0.0)), i, j)
            for i in side
            for j in other
            if (i, j) not in chosen
            and (j, i) not in chosen
            and max(cov.get((i, j), 0.0), cov.get((j, i), 0.0)) >= min_overlap
        ]
        if not cand:
            for i in side:
                for j in other:
                    virtual[i, j] = virtual[j, i] = need / max(len(side) * len(other), 1) + 1e-9
            continue
        o, i, j = max(cand)
        for p in ((i, j), (j, i)):
            if cov.get(p, 0.0) >= min_overlap:
                chosen.add(p)
                added.append(p)
        W[i, j] = W[j, i] = o
    return added


def components(links: list[tuple[int, int]], n: int) -> list[set[int]]:
    """The connected components of cameras ``0..n-1`` under the pairs ``links``."""
    adj: dict[int, set[int]] = {c: set() for c in range(n)}
    for a, b in links:
        adj[a].add(b)
        adj[b].add(a)
    seen: set[int] = set()
    out = []
    for c in range(n):
        if c in seen:
            continue
        comp, todo = {c}, [c]
        while todo:
            for d in adj[todo.pop()] - comp:
                comp.add(d)
                todo.append(d)
        seen |= comp
        out.append(comp)
    return out


def reachable(links: list[tuple[int, int]], reference: int, n: int) -> set[int]:
    """The cameras that data links (pairs ``links``) connect to ``reference``."""
    return next(g for g in components(links, n) if reference in g)
