"""The linear assignment problem (one-to-one matching of least total cost), as
``scipy.optimize.linear_sum_assignment`` solves it, without importing ``scipy.optimize``.

The stages match a few dozen nodes at a time (correspondence, change detection), and importing
``scipy.optimize`` for that costs 0.12 CPU s per process on the project's 2-core machine (its
package imports every solver it has): more than a tenth of a ``prose register`` run's imports
(docs/pipeline.md, "Fifth round"). This is the shortest augmenting path algorithm with row and
column potentials (Kuhn-Munkres in the O(n² m) form: one row added at a time, Dijkstra over
the columns on reduced costs), vectorised over the columns. ``tests/test_assignment.py`` checks
it against scipy's solver on random, rectangular, tied and infinite-cost problems.
"""

from __future__ import annotations

import numpy as np


def linear_sum_assignment(cost: np.ndarray, maximize: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64, rows ascending) of a one-to-one assignment of ``min(n, m)``
    pairs of least total ``cost`` (n, m) (greatest with ``maximize``), as scipy's function of the
    name. Entries of +inf (-inf with ``maximize``) are forbidden; a problem with no assignment
    avoiding them raises ``ValueError``, as does NaN."""
    c = np.array(cost, dtype=np.float64)
    if c.ndim != 2:
        raise ValueError(f"expected a matrix (2-d array), got a {c.ndim}-d array")
    if np.isnan(c).any() or (np.isinf(c) & ((c < 0) if not maximize else (c > 0))).any():
        raise ValueError("matrix contains invalid numeric entries")
    if maximize:
        c = -c
    transposed = c.shape[0] > c.shape[1]
    if transposed:
        c = c.T
    n, m = c.shape
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    finite = np.isfinite(c)
    if not finite.any(axis=1).all():
        raise ValueError("cost matrix is infeasible")
    # Forbidden entries as a cost above any assignment of allowed ones; then checked at the end.
    span = float(np.ptp(c[finite])) if finite.any() else 0.0
    big = float(c[finite].max(initial=0.0)) + (span + 1.0) * (n + 1)
    owner = _augment(np.where(finite, c, big))
    cols = np.flatnonzero(owner[1:]).astype(np.int64)
    rows = owner[1:][cols] - 1
    if not finite[rows, cols].all():
        raise ValueError("cost matrix is infeasible")
    if transposed:
        rows, cols = cols, rows
    order = np.argsort(rows, kind="stable")
    return rows[order].astype(np.int64), cols[order].astype(np.int64)


def _augment(c: np.ndarray) -> np.ndarray:
    """Column (1-based) -> its row (1-based; 0: free) of a least-cost assignment of every row of
    the finite cost matrix ``c`` (n, m), n <= m: rows added one at a time, each by the shortest
    path over the columns on costs reduced by the potentials ``u`` (rows) and ``v`` (columns)."""
    n, m = c.shape
    u, v = np.zeros(n + 1), np.zeros(m + 1)  # potentials; index 0 is the virtual start
    owner = np.zeros(m + 1, np.int64)  # column j (1-based) -> its row (1-based), 0: free
    for i in range(1, n + 1):
        owner[0] = i
        j0 = 0
        dist = np.full(m + 1, np.inf)
        way = np.zeros(m + 1, np.int64)
        used = np.zeros(m + 1, bool)
        while True:
            used[j0] = True
            row = owner[j0]
            reduced = c[row - 1] - u[row] - v[1:]
            free = ~used[1:]
            better = free & (reduced < dist[1:])
            dist[1:][better] = reduced[better]
            way[1:][better] = j0
            candidates = np.where(free, dist[1:], np.inf)
            j1 = int(np.argmin(candidates)) + 1
            delta = candidates[j1 - 1]
            u[owner[used]] += delta
            v[used] -= delta
            dist[1:][free] -= delta
            j0 = j1
            if owner[j0] == 0:
                break
        while j0:  # augment along the path back to the virtual start
            j1 = way[j0]
            owner[j0] = owner[j1]
            j0 = j1
    return owner
