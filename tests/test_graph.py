"""Tests for canconsensus.consensus.graph: the leader-follower digraph and its Laplacian."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.consensus.graph import CommunicationGraph
from canconsensus.errors import GraphError

PAPER_EDGES = [[0, 1], [0, 3], [1, 2], [2, 1], [2, 3], [3, 2]]
PAPER_LBAR = np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 2.0]])


@pytest.fixture
def paper() -> CommunicationGraph:
    return CommunicationGraph.from_edges(3, PAPER_EDGES)


def test_paper_lbar(paper: CommunicationGraph) -> None:
    np.testing.assert_array_equal(paper.lbar(), PAPER_LBAR)


def test_paper_adjacency_and_laplacian(paper: CommunicationGraph) -> None:
    a = paper.adjacency()
    assert a.shape == (4, 4)
    # a_ij = 1 <=> (j, i) is an edge: i listens to j.
    expected = np.zeros((4, 4))
    for j, i in PAPER_EDGES:
        expected[i, j] = 1.0
    np.testing.assert_array_equal(a, expected)
    lap = paper.laplacian()
    np.testing.assert_array_equal(lap, np.diag(a.sum(axis=1)) - a)
    np.testing.assert_array_equal(lap[0], np.zeros(4))  # the leader has no input
    np.testing.assert_allclose(lap @ np.ones(4), np.zeros(4))  # L 1 = 0
    assert np.all(np.diag(a) == 0)


def test_paper_neighbours(paper: CommunicationGraph) -> None:
    assert paper.in_neighbours(0) == ()
    assert paper.in_neighbours(1) == ((0, 1.0), (2, 1.0))
    assert paper.in_neighbours(2) == ((1, 1.0), (3, 1.0))
    assert paper.in_neighbours(3) == ((0, 1.0), (2, 1.0))
    assert paper.out_neighbours(0) == (1, 3)
    assert paper.out_neighbours(1) == (2,)
    assert paper.out_neighbours(2) == (1, 3)
    assert paper.out_neighbours(3) == (2,)
    assert paper.n_agents == 4
    assert paper.n_followers == 3


def test_paper_lbar_positive_definite(paper: CommunicationGraph) -> None:
    # Leader reachable from every follower => Lbar's eigenvalues have positive real parts.
    assert np.all(np.linalg.eigvals(paper.lbar()).real > 0)


def test_edge_order_does_not_matter() -> None:
    a = CommunicationGraph.from_edges(3, PAPER_EDGES)
    b = CommunicationGraph.from_edges(3, list(reversed(PAPER_EDGES)))
    assert a == b
    np.testing.assert_array_equal(a.lbar(), b.lbar())


def test_weights() -> None:
    g = CommunicationGraph.from_edges(2, [[0, 1, 2.5], [1, 2, 0.5], [2, 1]])
    np.testing.assert_array_equal(g.adjacency()[1], [2.5, 0.0, 1.0])
    np.testing.assert_array_equal(g.lbar(), [[3.5, -1.0], [-0.5, 0.5]])
    assert g.in_neighbours(1) == ((0, 2.5), (2, 1.0))


def test_unreachable_followers_are_named() -> None:
    # 0 -> 1 only; 2 and 3 talk among themselves but nobody reaches them.
    with pytest.raises(GraphError) as info:
        CommunicationGraph.from_edges(3, [[0, 1], [2, 3], [3, 2]])
    numbers = set(re.findall(r"\d+", str(info.value)))
    assert {"2", "3"} <= numbers
    assert "1" not in numbers


def test_single_unreachable_follower_named() -> None:
    with pytest.raises(GraphError, match=r"\b4\b"):
        CommunicationGraph.from_edges(4, [[0, 1], [1, 2], [2, 3]])


def test_reachability_through_a_chain() -> None:
    g = CommunicationGraph.from_edges(4, [[0, 1], [1, 2], [2, 3], [3, 4]])
    assert g.out_neighbours(3) == (4,)


def test_edges_away_from_leader_only() -> None:
    # Followers point at each other but the leader talks to no one.
    with pytest.raises(GraphError, match="1"):
        CommunicationGraph.from_edges(2, [[1, 2], [2, 1]])


def test_self_loop() -> None:
    with pytest.raises(GraphError, match="self-loop"):
        CommunicationGraph.from_edges(2, [[0, 1], [1, 1], [1, 2]])


@pytest.mark.parametrize("edge", [[0, 4], [4, 1], [-1, 2], [0, 10]])
def test_node_out_of_range(edge: list[int]) -> None:
    with pytest.raises(GraphError, match="does not exist"):
        CommunicationGraph.from_edges(3, [[0, 1], [1, 2], [2, 3], edge])


def test_non_integer_node() -> None:
    with pytest.raises(GraphError):
        CommunicationGraph.from_edges(2, [[0, 1], [1.5, 2]])
    with pytest.raises(GraphError):
        CommunicationGraph.from_edges(2, [[0, 1], [True, 2]])


def test_edge_into_leader() -> None:
    with pytest.raises(GraphError, match="leader"):
        CommunicationGraph.from_edges(2, [[0, 1], [1, 2], [1, 0]])


def test_duplicate_edge() -> None:
    with pytest.raises(GraphError, match="twice"):
        CommunicationGraph.from_edges(2, [[0, 1], [1, 2], [0, 1]])


def test_duplicate_edge_with_weight() -> None:
    with pytest.raises(GraphError, match="twice"):
        CommunicationGraph.from_edges(2, [[0, 1], [1, 2], [0, 1, 3.0]])


@pytest.mark.parametrize("weight", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_weight(weight: float) -> None:
    with pytest.raises(GraphError, match="weight"):
        CommunicationGraph.from_edges(1, [[0, 1, weight]])


@pytest.mark.parametrize("row", [[0], [0, 1, 1.0, 2.0], []])
def test_malformed_edge(row: list[float]) -> None:
    with pytest.raises(GraphError):
        CommunicationGraph.from_edges(1, [row])


@pytest.mark.parametrize("n", [0, -1, 1.5, "3"])
def test_bad_follower_count(n: object) -> None:
    with pytest.raises(GraphError):
        CommunicationGraph.from_edges(n, [[0, 1]])  # type: ignore[arg-type]


def test_graph_error_is_value_error() -> None:
    assert issubclass(GraphError, ValueError)


@st.composite
def reachable_graphs(draw: st.DrawFn) -> tuple[int, list[list[float]]]:
    """A spanning tree from the leader plus random extra edges and weights."""
    n = draw(st.integers(min_value=1, max_value=8))
    edges: dict[tuple[int, int], float] = {}
    for i in range(1, n + 1):
        parent = draw(st.integers(min_value=0, max_value=i - 1))
        edges[(parent, i)] = draw(st.floats(min_value=0.1, max_value=5.0))
    extra = draw(
        st.lists(st.tuples(st.integers(0, n), st.integers(1, n), st.floats(0.1, 5.0)), max_size=12)
    )
    for j, i, w in extra:
        if j != i:
            edges.setdefault((j, i), w)
    rows = [[j, i, w] for (j, i), w in edges.items()]
    return n, draw(st.permutations(rows))


@pytest.mark.slow
@settings(max_examples=150, deadline=None)
@given(reachable_graphs())
def test_laplacian_properties(graph: tuple[int, list[list[float]]]) -> None:
    n, rows = graph
    g = CommunicationGraph.from_edges(n, rows)
    a = g.adjacency()
    lap = g.laplacian()
    lbar = g.lbar()
    assert lbar.shape == (n, n)
    np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_array_equal(lbar, lap[1:, 1:])
    # Off-diagonal entries non-positive, diagonal is the in-degree.
    off = lbar - np.diag(np.diag(lbar))
    assert np.all(off <= 0)
    np.testing.assert_allclose(np.diag(lbar), a[1:].sum(axis=1))
    # Every follower is reachable from the leader: Lbar is non-singular, eigenvalues in the RHP.
    assert np.all(np.linalg.eigvals(lbar).real > 1e-12)
    # Neighbour lists agree with the adjacency matrix.
    for i in range(n + 1):
        assert [(j, w) for j, w in g.in_neighbours(i)] == [
            (j, a[i, j]) for j in range(n + 1) if a[i, j] > 0
        ]
        assert g.out_neighbours(i) == tuple(k for k in range(n + 1) if a[k, i] > 0)
