"""Graph topology of the rig (Section II): directed weighted graphs, node 0 is the leader.

Convention: ``A[i, j]`` is the weight with which node j influences node i (row i lists the
in-neighbours of i). This is the printed eq. 1 (A[i, 0] = 1 for the star); Definition 2 states
the transpose. With it, eq. 5 reads E = (A o D) 1 and gives E_i = sum_j A_ij (theta_i - theta_j),
which for the star is eq. 6.

The incidence matrix M (eq. 2) has one column per edge (j -> i): +1 at the start j, -1 at the
end i, and L = M W M^T (eq. 3) is the *undirected* weighted Laplacian, as in the paper. The
directed (in-degree) Laplacian diag(A 1) - A is ``in_laplacian``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from canflock.control.errors import ParamError, require_nonnegative
from canflock.control.plants import STRICT_DATA

TopologyKind = Literal["star", "chain", "ring", "complete", "custom"]
TOPOLOGY_KINDS: tuple[TopologyKind, ...] = ("star", "chain", "ring", "complete", "custom")


def star(n: int, weight: float = 1.0) -> np.ndarray:
    """Fig. 1: the leader drives each of n followers, no follower-follower edges."""
    A = np.zeros((n + 1, n + 1))
    A[1:, 0] = weight
    return A


def chain(n: int, weight: float = 1.0) -> np.ndarray:
    """0 -> 1 -> 2 -> ... -> n: each follower follows the previous motor."""
    A = np.zeros((n + 1, n + 1))
    for i in range(1, n + 1):
        A[i, i - 1] = weight
    return A


def ring(n: int, weight: float = 1.0) -> np.ndarray:
    """The leader pins follower 1; followers form the directed ring 1 -> 2 -> ... -> n -> 1."""
    A = chain(n, weight)
    if n > 1:
        A[1, n] = weight
    return A


def complete(n: int, weight: float = 1.0) -> np.ndarray:
    """The leader drives every follower and every follower hears every other follower."""
    A = np.full((n + 1, n + 1), weight)
    A[0, :] = 0.0
    np.fill_diagonal(A, 0.0)
    return A


_BUILDERS = {"star": star, "chain": chain, "ring": ring, "complete": complete}


@dataclass(frozen=True)
class Topology:
    """A directed weighted graph over the leader (node 0) and followers 1..n.

    kind: a named shape (star, chain, ring, complete) or ``custom`` with an explicit
    ``adjacency`` ((n+1) x (n+1), row i = in-neighbours of i); weight: the weight of the named
    shape's edges; adjacency: the graph of ``custom``. ``follower_coupling`` adds, on
    top of the named shape, edges of that weight between neighbouring followers in both
    directions (flocking: every follower feels the APF force of its neighbours, 1-2, 2-3, ...).
    """

    kind: TopologyKind = "star"
    weight: float = 1.0
    follower_coupling: float = 0.0
    adjacency: tuple[tuple[float, ...], ...] = ()

    __pydantic_config__: ClassVar = STRICT_DATA

    def __post_init__(self) -> None:
        if self.kind not in TOPOLOGY_KINDS:
            raise ParamError(
                "kind", f"unknown topology {self.kind!r} (choose from {', '.join(TOPOLOGY_KINDS)})"
            )
        require_nonnegative("weight", self.weight)
        require_nonnegative("follower_coupling", self.follower_coupling)
        if self.kind == "custom":
            if not self.adjacency:
                raise ParamError("adjacency", "a custom topology needs an adjacency matrix")
            validate_adjacency(np.array(self.adjacency, dtype=float))
        elif self.adjacency:
            raise ParamError(
                "adjacency", f"only a custom topology takes one (kind is {self.kind!r})"
            )

    def matrix(self, n: int) -> np.ndarray:
        """The (n+1) x (n+1) adjacency matrix for n followers."""
        if self.kind == "custom":
            A = np.array(self.adjacency, dtype=float)
            if A.shape != (n + 1, n + 1):
                raise ParamError(
                    "adjacency",
                    f"is {A.shape[0]}x{A.shape[1]}, needs {n + 1}x{n + 1} for {n} followers",
                )
        else:
            A = _BUILDERS[self.kind](n, self.weight)
        if self.follower_coupling > 0:
            for i in range(1, n):
                A[i, i + 1] += self.follower_coupling
                A[i + 1, i] += self.follower_coupling
        validate_adjacency(A)
        return A


def validate_adjacency(A: np.ndarray) -> None:
    """Raise ParamError unless A is a usable leader-follower graph.

    Square, finite, non-negative, no self loops, the leader has no in-neighbours, and every
    follower is reachable from the leader (a spanning tree rooted at node 0; otherwise that
    follower can never synchronize).
    """
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 2:
        raise ParamError("adjacency", f"must be a square matrix of size >= 2 (got shape {A.shape})")
    if not np.all(np.isfinite(A)) or np.any(A < 0):
        raise ParamError("adjacency", "weights must be finite and >= 0")
    if np.any(np.diag(A) != 0):
        raise ParamError("adjacency", "self loops (non-zero diagonal) are not allowed")
    if np.any(A[0] != 0):
        raise ParamError("adjacency", "row 0 must be zero: the leader follows nobody")
    reached = {0}
    frontier = [0]
    while frontier:
        j = frontier.pop()
        for i in np.nonzero(A[:, j] > 0)[0]:
            if int(i) not in reached:
                reached.add(int(i))
                frontier.append(int(i))
    missing = sorted(set(range(A.shape[0])) - reached)
    if missing:
        raise ParamError(
            "adjacency", f"follower(s) {missing} cannot be reached from the leader (node 0)"
        )


def edges(A: np.ndarray) -> list[tuple[int, int]]:
    """Edges (start j, end i) with A[i, j] > 0, ordered by start then end (as eq. 2)."""
    ends, starts = np.nonzero(A > 0)
    return sorted(zip(starts.tolist(), ends.tolist(), strict=True))


def incidence(A: np.ndarray) -> np.ndarray:
    """Incidence matrix M (eq. 2): +1 at an edge's start, -1 at its end, one column per edge."""
    es = edges(A)
    M = np.zeros((A.shape[0], len(es)))
    for col, (j, i) in enumerate(es):
        M[j, col] = 1.0
        M[i, col] = -1.0
    return M


def laplacian(A: np.ndarray) -> np.ndarray:
    """L = M W M^T (eq. 3): the undirected weighted Laplacian of the graph."""
    M = incidence(A)
    w = np.array([A[i, j] for j, i in edges(A)])
    return (M * w) @ M.T


def in_laplacian(A: np.ndarray) -> np.ndarray:
    """The directed in-degree Laplacian diag(A 1) - A."""
    return np.diag(A.sum(axis=1)) - A


def position_matrix(theta: np.ndarray) -> np.ndarray:
    """D_ij = theta_i - theta_j (eq. 4); theta (..., n+1) -> (..., n+1, n+1)."""
    return theta[..., :, None] - theta[..., None, :]


def graph_error(A: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """E = (A o D) 1 (eq. 5): E_i = sum_j A_ij (theta_i - theta_j); theta (..., n+1)."""
    return (A * position_matrix(theta)).sum(axis=-1)
