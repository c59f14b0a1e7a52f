import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from conftest import ellipse_labels
from lasersteer import OrderingError, plan_scan, solve_order
from lasersteer.planning.ordering import sequence_cost, sequence_to_tour, tour_to_sequence


def _instance(rng, n, spread=400.0):
    """Realistic nodes: region centres spread out, the two nodes a region length apart."""
    c = rng.uniform(0, spread, (n, 2))
    ang = rng.uniform(0, np.pi, n)
    half = rng.uniform(5, 30, n)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    return rng.uniform(0, spread, 2), np.stack([c - half, c + half], axis=1)


def _check_sequence(seq, n):
    assert seq[0] == 0 and len(seq) == 2 * n + 1
    for i in range(1, n + 1):
        a, b = seq[2 * i - 1], seq[2 * i]
        assert abs(a - b) == 1
        k = (1 + a + b) / 4
        assert k == int(k) and 1 <= k <= n
    assert sorted(seq[1:]) == list(range(1, 2 * n + 1))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 7), uniform_nodes=st.booleans())
def test_exact_equals_brute_force(seed, n, uniform_nodes):
    rng = np.random.default_rng(seed)
    if uniform_nodes:
        start, nodes = rng.uniform(0, 500, 2), rng.uniform(0, 500, (n, 2, 2))
    else:
        start, nodes = _instance(rng, n)
    brute = solve_order(start, nodes, "brute")
    exact = solve_order(start, nodes, "exact")
    assert exact.cost_px == pytest.approx(brute.cost_px, abs=1e-6)
    _check_sequence(exact.sequence, n)
    _check_sequence(brute.sequence, n)
    assert exact.cost_px == pytest.approx(sequence_cost(start, nodes, exact.sequence))


def test_brute_force_checks_n8_against_exact(rng):
    start, nodes = _instance(rng, 8)
    assert solve_order(start, nodes, "brute").cost_px == pytest.approx(solve_order(start, nodes, "exact").cost_px)


@pytest.mark.parametrize("n", [3, 9, 12])
def test_heuristic_is_valid_and_never_better_than_optimal(rng, n):
    for _ in range(5):
        start, nodes = _instance(rng, n)
        exact = solve_order(start, nodes, "exact")
        heur = solve_order(start, nodes, "heuristic")
        _check_sequence(heur.sequence, n)
        assert heur.cost_px >= exact.cost_px - 1e-6
        assert heur.cost_px <= 1.15 * exact.cost_px


def test_heuristic_beats_greedy_nearest_neighbour_at_scale(rng):
    from lasersteer.planning.ordering import _entry_exit, _greedy

    start, nodes = _instance(rng, 200, spread=3000)
    entry, exit_ = _entry_exit(nodes)
    perm, flip = _greedy(start, entry, exit_)
    greedy = sequence_cost(start, nodes, tour_to_sequence(perm, flip))
    heur = solve_order(start, nodes, "heuristic")
    _check_sequence(heur.sequence, 200)
    assert heur.cost_px < 0.95 * greedy


def test_ortools_gives_a_valid_tour_close_to_optimal(rng):
    pytest.importorskip("ortools")
    start, nodes = _instance(rng, 7)
    res = solve_order(start, nodes, "ortools", time_limit_s=1.0)
    _check_sequence(res.sequence, 7)
    assert res.cost_px <= 1.05 * solve_order(start, nodes, "exact").cost_px


def test_auto_picks_exact_for_small_and_heuristic_for_large(rng):
    assert solve_order(*_instance(rng, 5), "auto").method == "exact"
    assert solve_order(*_instance(rng, 30), "auto").method == "heuristic"


def test_sequence_round_trip_and_validation():
    perm, flip = (1, 0, 4, 3, 2), (False, True, False, True, False)
    seq = tour_to_sequence(perm, flip)
    assert seq == (0, 3, 4, 2, 1, 9, 10, 8, 7, 5, 6)
    assert sequence_to_tour(seq) == (perm, flip)
    with pytest.raises(OrderingError):
        sequence_to_tour((0, 2, 3))  # 2 and 3 belong to different regions
    with pytest.raises(OrderingError):
        sequence_to_tour((1, 2))


def test_bad_input():
    with pytest.raises(OrderingError, match="unknown"):
        solve_order((0, 0), np.zeros((2, 2, 2)), "magic")
    with pytest.raises(OrderingError, match="shape"):
        solve_order((0, 0), np.zeros((2, 3)), "exact")
    with pytest.raises(OrderingError, match="too many"):
        solve_order((0, 0), np.random.default_rng(0).uniform(0, 9, (9, 2, 2)), "brute")
    with pytest.raises(OrderingError, match="finite"):
        solve_order((np.nan, 0), np.zeros((2, 2, 2)), "exact")


# Five ellipses laid out so that the optimum is the paper's example order (§II-C, Fig. 4).
PAPER_LAYOUT = [(78, 157, 51, 12, -14), (67, 221, 53, 12, -22), (292, 223, 56, 12, 7),
                (150, 279, 48, 12, 58), (111, 284, 42, 12, 50)]


@pytest.mark.parametrize("order", ["exact", "brute", "heuristic"])
def test_paper_example_order_is_reproduced(order):
    labels = ellipse_labels((400, 400), PAPER_LAYOUT)
    plan = plan_scan(labels=labels, start=(38, 248), order=order)
    if order != "heuristic":
        assert plan.order == (0, 3, 4, 2, 1, 9, 10, 8, 7, 5, 6)
    else:
        _check_sequence(plan.order, 5)
