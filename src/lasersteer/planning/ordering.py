"""Inter-region order: the paper's augmented TSP (§II-C, eq. 6-8).

Nodes: 0 is the laser's start; region k (1-based) owns nodes 2k-1 and 2k, its
two principal-axis end points. A solution is the paper's sequence
S = (s_0, s_1, ..., s_2n) with s_0 = 0 and each region's two nodes adjacent
(|s_{2i-1} - s_{2i}| = 1, (1 + s_{2i-1} + s_{2i}) / 4 = k). Its cost is the open
path length sum_i d(s_i, s_{i+1}) (no return to the start); the distance
between a region's own two nodes is included, as in eq. 6, though it does not
depend on the order.

Internally a tour is a region order ``perm`` (0-based region indices) and a
direction per visited region: ``flip = False`` enters at node 2k-1 and leaves
at 2k.

Solvers, all behind :func:`solve_order`:

``brute``      every order and direction (the paper's "every possible path"); n <= 8.
``exact``      Held-Karp dynamic programming over (subset, last region, exit node),
               vectorised over the subsets of each size; optimal, n = 12 in ~10 ms.
``heuristic``  greedy construction, then 2-opt (segment reversal, which also flips
               the regions inside), or-opt block moves with either orientation, and an
               exact O(n) direction pass for the fixed order, until no move improves;
               then a seeded iterated local search (double-bridge kicks) for n <= 500.
``ortools``    OR-Tools routing on the GTSP form (one node per region direction, a
               disjunction per region), guided local search, for comparison at scale.
``auto``       ``exact`` up to :data:`EXACT_MAX_REGIONS` regions, ``heuristic`` above.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..errors import NotAvailableError, OrderingError

__all__ = ["OrderResult", "solve_order", "sequence_cost", "ORDER_METHODS", "EXACT_MAX_REGIONS",
           "BRUTE_MAX_REGIONS", "tour_to_sequence", "sequence_to_tour"]

#: Largest n for which ``auto`` uses the exact DP (2^n * (2n)^2 work; n = 13 takes ~0.1 s).
EXACT_MAX_REGIONS = 13
#: Largest n the brute-force enumeration accepts (n! 2^n tours).
BRUTE_MAX_REGIONS = 8
ORDER_METHODS = ("auto", "exact", "brute", "heuristic", "ortools")


@dataclass(frozen=True)
class OrderResult:
    """Solved order.

    Attributes:
        sequence: the paper's S, node numbers, starting with 0.
        perm: visited region indices (0-based), in order.
        flip: per visited region, True when it is entered at node 2k (its second node).
        cost_px: open path length through the nodes (eq. 6), pixels.
        method: the solver that produced it.
    """

    sequence: tuple[int, ...]
    perm: tuple[int, ...]
    flip: tuple[bool, ...]
    cost_px: float
    method: str


def _validate(start_xy, nodes) -> tuple[np.ndarray, np.ndarray]:
    start = np.asarray(start_xy, float).reshape(2)
    nodes = np.asarray(nodes, float)
    if nodes.ndim != 3 or nodes.shape[1:] != (2, 2):
        raise OrderingError(f"nodes must have shape (n, 2, 2) (two (x, y) end points per region), got {nodes.shape}")
    if not (np.all(np.isfinite(nodes)) and np.all(np.isfinite(start))):
        raise OrderingError("node or start coordinates are not finite; check the regions and the start point")
    return start, nodes


def tour_to_sequence(perm, flip) -> tuple[int, ...]:
    """Region order and directions to the paper's node sequence S."""
    seq = [0]
    for k, f in zip(perm, flip):
        a, b = 2 * k + 1, 2 * k + 2
        seq += [b, a] if f else [a, b]
    return tuple(seq)


def sequence_to_tour(sequence) -> tuple[tuple[int, ...], tuple[bool, ...]]:
    """The paper's S back to (perm, flip); raises OrderingError if S breaks eq. 7."""
    s = list(sequence)
    if not s or s[0] != 0 or len(s) % 2 != 1:
        raise OrderingError(f"a sequence must start with node 0 and hold 2n + 1 nodes, got {s}")
    perm, flip = [], []
    for i in range(1, len(s), 2):
        a, b = s[i], s[i + 1]
        k = (1 + a + b) / 4
        if abs(a - b) != 1 or k != int(k) or min(a, b) != 2 * int(k) - 1:
            raise OrderingError(f"nodes {a} and {b} at positions {i}, {i + 1} are not one region's pair")
        perm.append(int(k) - 1)
        flip.append(a > b)
    if sorted(perm) != list(range(len(perm))):
        raise OrderingError(f"sequence {s} does not visit every region exactly once")
    return tuple(perm), tuple(flip)


def sequence_cost(start_xy, nodes, sequence) -> float:
    """Open path length through the node sequence S (paper eq. 6), in pixels."""
    start, nodes = _validate(start_xy, nodes)
    pts = np.vstack([start, nodes.reshape(-1, 2)])
    s = np.asarray(sequence, int)
    return float(np.hypot(*np.diff(pts[s], axis=0).T).sum())


def _entry_exit(nodes: np.ndarray):
    """entry[k, f], exit[k, f]: points (x, y) of region k traversed with flip f."""
    entry = np.stack([nodes[:, 0], nodes[:, 1]], axis=1)  # (n, 2 flips, 2)
    exit_ = np.stack([nodes[:, 1], nodes[:, 0]], axis=1)
    return entry, exit_


def _intra(nodes: np.ndarray) -> float:
    return float(np.hypot(*(nodes[:, 1] - nodes[:, 0]).T).sum())


def _result(start, nodes, perm, flip, method) -> OrderResult:
    perm = tuple(int(k) for k in perm)
    flip = tuple(bool(f) for f in flip)
    seq = tour_to_sequence(perm, flip)
    return OrderResult(seq, perm, flip, sequence_cost(start, nodes, seq), method)


def _brute(start, nodes) -> OrderResult:
    n = len(nodes)
    if n > BRUTE_MAX_REGIONS:
        raise OrderingError(f"brute force enumerates n! 2^n tours; {n} regions is too many "
                            f"(max {BRUTE_MAX_REGIONS}); use order='exact' or 'heuristic'")
    entry, exit_ = _entry_exit(nodes)
    flips = np.array(list(itertools.product([0, 1], repeat=n)), dtype=int).reshape(-1, n)  # (2^n, n)
    best = (np.inf, None, None)
    perms = np.array(list(itertools.permutations(range(n))), dtype=int).reshape(-1, n)
    for chunk in np.array_split(perms, max(1, len(perms) // 2048)):
        # (P, F, n, 2) entry and exit points of every tour in the chunk.
        e = entry[chunk[:, None, :], flips[None, :, :]]
        x = exit_[chunk[:, None, :], flips[None, :, :]]
        cost = np.hypot(*(e[:, :, 0] - start).transpose(2, 0, 1))
        if n > 1:
            cost = cost + np.hypot(*(e[:, :, 1:] - x[:, :, :-1]).transpose(3, 0, 1, 2)).sum(-1)
        i = np.unravel_index(np.argmin(cost), cost.shape)
        if cost[i] < best[0] - 1e-9:
            best = (cost[i], chunk[i[0]], flips[i[1]])
    return _result(start, nodes, best[1], best[2].astype(bool), "brute")


def _exact(start, nodes) -> OrderResult:
    n = len(nodes)
    if n > 20:
        raise OrderingError(f"the exact DP needs 2^n states; {n} regions is too many (max 20); use 'heuristic'")
    entry, exit_ = _entry_exit(nodes)
    m = 2 * n  # state column c = 2k + f: region k, traversed with flip f, ends at exit_[k, f]
    E = entry.reshape(m, 2)
    X = exit_.reshape(m, 2)
    link = np.hypot(*(X[:, None, :] - E[None, :, :]).transpose(2, 0, 1))  # exit of c -> entry of c'
    full = 1 << n
    dp = np.full((full, m), np.inf)
    parent = np.full((full, m), -1, dtype=np.int32)
    for k in range(n):
        for f in range(2):
            dp[1 << k, 2 * k + f] = np.hypot(*(E[2 * k + f] - start))
    masks = np.arange(full)
    popcount = np.array([bin(v).count("1") for v in range(full)])
    region_of = np.arange(m) // 2
    for size in range(1, n):
        layer = masks[popcount == size]
        # cand[mask, c, c'] = dp[mask, c] + link[c, c']; best predecessor for each target column c'.
        for chunk in np.array_split(layer, max(1, len(layer) * m * m // 4_000_000)):
            cand = dp[chunk][:, :, None] + link[None, :, :]
            best_prev = np.argmin(cand, axis=1)
            best_val = np.take_along_axis(cand, best_prev[:, None, :], axis=1)[:, 0, :]
            for k in range(n):
                free = (chunk >> k) & 1 == 0
                if not free.any():
                    continue
                src = chunk[free]
                tgt = src | (1 << k)
                cols = [2 * k, 2 * k + 1]
                val = best_val[free][:, cols]
                better = val < dp[tgt][:, cols]
                cur = dp[tgt[:, None], cols]
                dp[tgt[:, None], cols] = np.where(better, val, cur)
                par = parent[tgt[:, None], cols]
                parent[tgt[:, None], cols] = np.where(better, best_prev[free][:, cols], par)
    last = int(np.argmin(dp[full - 1]))
    order = []
    mask, c = full - 1, last
    while c >= 0:
        order.append(c)
        prev = int(parent[mask, c])
        mask ^= 1 << int(region_of[c])
        c = prev
    order.reverse()
    return _result(start, nodes, [c // 2 for c in order], [c % 2 == 1 for c in order], "exact")


def _tour_cost(start, entry, exit_, perm, flip) -> float:
    e = entry[perm, flip]
    x = exit_[perm, flip]
    return float(np.hypot(*(e[0] - start)) + np.hypot(*(e[1:] - x[:-1]).T).sum())


def _greedy(start, entry, exit_):
    n = len(entry)
    left = np.ones(n, bool)
    cur = start
    perm, flip = [], []
    for _ in range(n):
        d = np.hypot(*(entry - cur).transpose(2, 0, 1))  # (n, 2)
        d[~left] = np.inf
        k, f = np.unravel_index(np.argmin(d), d.shape)
        perm.append(k)
        flip.append(f)
        left[k] = False
        cur = exit_[k, f]
    return np.array(perm), np.array(flip)


def _best_flips(start, entry, exit_, perm):
    """Optimal directions for a fixed order: a two-state Viterbi pass, O(n)."""
    n = len(perm)
    cost = np.hypot(*(entry[perm[0]] - start).T)  # (2,)
    back = np.zeros((n, 2), int)
    for i in range(1, n):
        step = np.hypot(*(exit_[perm[i - 1]][:, None, :] - entry[perm[i]][None, :, :]).transpose(2, 0, 1))
        tot = cost[:, None] + step
        back[i] = np.argmin(tot, axis=0)
        cost = tot[back[i], [0, 1]]
    flip = np.zeros(n, int)
    flip[-1] = int(np.argmin(cost))
    for i in range(n - 1, 0, -1):
        flip[i - 1] = back[i, flip[i]]
    return flip


def _two_opt(start, entry, exit_, perm, flip) -> bool:
    """One sweep of segment reversals; reversing perm[i..j] also flips those regions."""
    n = len(perm)
    improved = False
    for i in range(n):
        e = entry[perm, flip]
        x = exit_[perm, flip]
        prev = start if i == 0 else x[i - 1]
        j = np.arange(i + 1, n)
        if len(j) == 0:
            continue
        nxt_exists = j + 1 < n
        nxt = e[np.minimum(j + 1, n - 1)]
        old = np.hypot(*(prev - e[i])) + np.where(nxt_exists, np.hypot(*(x[j] - nxt).T), 0.0)
        # Reversed, region j is entered at its old exit and region i left at its old entry.
        new = np.hypot(*(prev - x[j]).T) + np.where(nxt_exists, np.hypot(*(e[i] - nxt).T), 0.0)
        gain = old - new
        b = int(np.argmax(gain))
        if gain[b] > 1e-9:
            jj = j[b]
            perm[i : jj + 1] = perm[i : jj + 1][::-1].copy()
            flip[i : jj + 1] = 1 - flip[i : jj + 1][::-1]
            improved = True
    return improved


def _or_opt(start, entry, exit_, perm, flip, max_block=3) -> bool:
    """Move blocks of 1..max_block regions elsewhere, in either orientation."""
    n = len(perm)
    improved = False
    for length in range(1, min(max_block, n - 1) + 1):
        i = 0
        while i + length <= n:
            e = entry[perm, flip]
            x = exit_[perm, flip]
            prev = start if i == 0 else x[i - 1]
            end = i + length - 1
            has_next = end + 1 < n
            remove_gain = np.hypot(*(prev - e[i])) + (np.hypot(*(x[end] - e[end + 1])) if has_next else 0.0)
            remove_gain -= np.hypot(*(prev - e[end + 1])) if has_next else 0.0
            rest = np.r_[0:i, end + 1 : n]
            bp, bf = perm[i : end + 1], flip[i : end + 1]
            # Insertion after position p of the remaining tour (p = -1: right after the start).
            r_x = np.vstack([start[None], x[rest]])  # point before each slot
            r_e = np.vstack([e[rest], np.full((1, 2), np.nan)])  # point after each slot (nan: end)
            base = np.nan_to_num(np.hypot(*(r_x - r_e).T), nan=0.0)
            best = (1e-9, None)
            for rev in (False, True):
                if rev:
                    b_in, b_out = exit_[bp[-1], bf[-1]], entry[bp[0], bf[0]]
                else:
                    b_in, b_out = entry[bp[0], bf[0]], exit_[bp[-1], bf[-1]]
                add = np.hypot(*(r_x - b_in).T) + np.nan_to_num(np.hypot(*(b_out - r_e).T), nan=0.0) - base
                slot = int(np.argmin(add))
                gain = remove_gain - add[slot]
                if gain > best[0]:
                    best = (gain, (slot, rev))
            if best[1] is not None:
                slot, rev = best[1]
                blk_p = bp[::-1].copy() if rev else bp.copy()
                blk_f = (1 - bf[::-1]) if rev else bf.copy()
                rp, rf = perm[rest], flip[rest]
                perm[:] = np.r_[rp[:slot], blk_p, rp[slot:]]
                flip[:] = np.r_[rf[:slot], blk_f, rf[slot:]]
                improved = True
            else:
                i += 1
    return improved


def _local_search(start, entry, exit_, perm, flip, max_rounds: int = 50):
    for _ in range(max_rounds):
        changed = _two_opt(start, entry, exit_, perm, flip)
        changed |= _or_opt(start, entry, exit_, perm, flip)
        new_flip = _best_flips(start, entry, exit_, perm)
        if _tour_cost(start, entry, exit_, perm, new_flip) < _tour_cost(start, entry, exit_, perm, flip) - 1e-9:
            flip[:] = new_flip
            changed = True
        if not changed:
            break


def _kicks_for(n: int) -> int:
    # Perturbation rounds: many where a local search is cheap, none past a few hundred regions
    # (there one local search already takes a second or more).
    return 0 if n < 4 or n > 500 else int(min(30, 3000 // n))


def _heuristic(start, nodes, seed: int = 0) -> OrderResult:
    """Greedy + local search, then iterated local search with double-bridge kicks (seeded)."""
    entry, exit_ = _entry_exit(nodes)
    perm, flip = _greedy(start, entry, exit_)
    _local_search(start, entry, exit_, perm, flip)
    best = (_tour_cost(start, entry, exit_, perm, flip), perm.copy(), flip.copy())
    n = len(perm)
    rng = np.random.default_rng(seed)
    for _ in range(_kicks_for(n)):
        a, b, c = np.sort(rng.choice(np.arange(1, n), size=3, replace=False))
        p, f = best[1], best[2]
        perm = np.r_[p[:a], p[b:c], p[a:b], p[c:]]
        flip = np.r_[f[:a], f[b:c], f[a:b], f[c:]]
        _local_search(start, entry, exit_, perm, flip)
        cost = _tour_cost(start, entry, exit_, perm, flip)
        if cost < best[0] - 1e-9:
            best = (cost, perm.copy(), flip.copy())
    return _result(start, nodes, best[1], best[2], "heuristic")


def _ortools(start, nodes, time_limit_s: float = 10.0) -> OrderResult:
    try:
        from ortools.constraint_solver import pywrapcp, routing_enums_pb2
    except ImportError as exc:  # pragma: no cover - depends on the optional extra
        raise NotAvailableError("order='ortools' needs OR-Tools: pip install 'lasersteer[ortools]'") from exc
    n = len(nodes)
    entry, exit_ = _entry_exit(nodes)
    # Nodes: 0 depot (start), 1..2n one per (region, flip), 2n+1 a free end (open path).
    scale = 1000.0
    pts_out = np.vstack([start[None], exit_.reshape(-1, 2)])
    pts_in = np.vstack([start[None], entry.reshape(-1, 2)])
    size = 2 * n + 2
    mat = np.zeros((size, size), dtype=np.int64)
    mat[: 2 * n + 1, : 2 * n + 1] = np.round(
        np.hypot(*(pts_out[:, None, :] - pts_in[None, :, :]).transpose(2, 0, 1)) * scale).astype(np.int64)
    mat[:, 0] = 0
    mat[2 * n + 1, :] = 0
    mat[:, 2 * n + 1] = 0
    manager = pywrapcp.RoutingIndexManager(size, 1, [0], [2 * n + 1])
    routing = pywrapcp.RoutingModel(manager)
    transit = routing.RegisterTransitMatrix(mat.tolist())
    routing.SetArcCostEvaluatorOfAllVehicles(transit)
    penalty = int(mat.max() * (n + 1) + 1)
    for k in range(n):
        routing.AddDisjunction([manager.NodeToIndex(1 + 2 * k), manager.NodeToIndex(2 + 2 * k)], penalty, 1)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(int(time_limit_s * 1000))
    sol = routing.SolveWithParameters(params)
    if sol is None:
        raise OrderingError("OR-Tools found no route; try order='heuristic'")
    idx = routing.Start(0)
    perm, flip = [], []
    while not routing.IsEnd(idx):
        node = manager.IndexToNode(idx)
        if 1 <= node <= 2 * n:
            perm.append((node - 1) // 2)
            flip.append((node - 1) % 2 == 1)
        idx = sol.Value(routing.NextVar(idx))
    return _result(start, nodes, perm, flip, "ortools")


def solve_order(start_xy, nodes, method: str = "auto", *, time_limit_s: float = 10.0) -> OrderResult:
    """Shortest open path from ``start_xy`` through every region, each entered at one node, left at the other.

    Args:
        start_xy: laser spot position (x, y) in pixels, node 0.
        nodes: (n, 2, 2) array, ``nodes[k]`` = the points of nodes 2k+1 and 2k+2.
        method: one of :data:`ORDER_METHODS`.
        time_limit_s: search time for ``ortools``.
    """
    start, nodes = _validate(start_xy, nodes)
    n = len(nodes)
    if method not in ORDER_METHODS:
        raise OrderingError(f"unknown order method {method!r}; choose one of: {', '.join(ORDER_METHODS)}")
    if n == 0:
        return OrderResult((0,), (), (), 0.0, method)
    if method == "auto":
        method = "exact" if n <= EXACT_MAX_REGIONS else "heuristic"
    solver = {"brute": _brute, "exact": _exact, "heuristic": _heuristic}.get(method)
    if solver is None:
        return _ortools(start, nodes, time_limit_s)
    return solver(start, nodes)
