"""Rigid graph theory of Section II-A: edge function, rigidity matrix, and the checks
that a formation is minimally and infinitesimally rigid and realisable in the plane.

Edges are given as an ``(n_edges, 2)`` integer array of vertex *indices* (0..n-1);
positions as an ``(n, 2)`` array [x m, y m] in the world frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from fleet.errors import ConfigError, check_keys

__all__ = [
    "RigidityProblem",
    "RigidityGram",
    "RigidityMonitorParams",
    "parse_rigidity_monitor",
    "DENSE_EIG_MAX_EDGES",
    "edge_function",
    "rigidity_matrix",
    "laman_redundant_edge",
    "realise_distances",
    "check_formation",
]


def edge_function(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Phi(p) of eq. (1): squared length of every edge, shape (n_edges,)."""
    rel = positions[edges[:, 0]] - positions[edges[:, 1]]
    return np.einsum("ij,ij->i", rel, rel)


def rigidity_matrix(positions: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """R(p) = 1/2 dPhi/dp of eq. (2), shape (n_edges, 2n).

    Row k holds (p_i - p_j)^T in the columns of vertex i and its negative in
    those of vertex j.
    """
    n = positions.shape[0]
    n_edges = edges.shape[0]
    rel = positions[edges[:, 0]] - positions[edges[:, 1]]
    r = np.zeros((n_edges, n, 2))
    rows = np.arange(n_edges)
    r[rows, edges[:, 0]] = rel
    r[rows, edges[:, 1]] = -rel
    return r.reshape(n_edges, 2 * n)


class RigidityProblem(ValueError):
    """The formation graph or its distances fail a rigidity requirement.

    ``edge`` is the index of the offending edge when one can be named,
    ``vertices`` the vertex indices of the offending subgraph.
    """

    def __init__(self, message: str, edge: int | None = None, vertices: tuple[int, ...] = ()) -> None:
        super().__init__(message)
        self.edge = edge
        self.vertices = vertices


def laman_redundant_edge(n: int, edges: np.ndarray) -> tuple[int, tuple[int, ...]] | None:
    """The (2, 3) pebble game: the first edge that over-braces a subgraph, or None.

    A graph is Laman-independent when every subset of k >= 2 vertices spans at
    most 2k - 3 edges. The pebble game inserts edges one at a time; an edge
    whose endpoints cannot gather four pebbles lies in a subgraph that
    already has 2k - 3 edges. Returns (edge index, vertices of that rigid
    subgraph).
    """
    pebbles = [2] * n
    out: list[list[int]] = [[] for _ in range(n)]  # directed edges v -> w: v "covers" the edge

    def find_pebble(start: int, blocked: set[int]) -> bool:
        # Depth-first search from `start` for a vertex with a free pebble,
        # reversing the path so the pebble moves to `start`.
        parent = {start: -1}
        stack = [start]
        while stack:
            v = stack.pop()
            for w in out[v]:
                if w in parent or w in blocked:
                    continue
                parent[w] = v
                if pebbles[w] > 0:
                    pebbles[w] -= 1
                    # reverse path start -> ... -> w
                    x = w
                    while parent[x] != -1:
                        p = parent[x]
                        out[p].remove(x)
                        out[x].append(p)
                        x = p
                    pebbles[start] += 1
                    return True
                stack.append(w)
        return False

    def reach(start: int) -> set[int]:
        seen = {start}
        stack = [start]
        while stack:
            v = stack.pop()
            for w in out[v]:
                if w not in seen:
                    seen.add(w)
                    stack.append(w)
        return seen

    for k, (u, v) in enumerate(edges.tolist()):
        while pebbles[u] < 2 and find_pebble(u, {v}):
            pass
        while pebbles[v] < 2 and find_pebble(v, {u}):
            pass
        if pebbles[u] + pebbles[v] < 4:
            return k, tuple(sorted(reach(u) | reach(v)))
        pebbles[u] -= 1
        out[u].append(v)
    return None


def realise_distances(
    n: int,
    edges: np.ndarray,
    distances: np.ndarray,
    guess: np.ndarray,
    rng: np.random.Generator,
    attempts: int = 8,
) -> np.ndarray | None:
    """A planar configuration p* with ||p_i - p_j|| = d_ij on every edge, or None.

    Solves the squared-distance equations by least squares, starting from
    `guess` (the initial positions) and then from random configurations.
    """
    target = distances**2
    scale = float(np.max(distances))
    starts = [guess.reshape(-1)] + [rng.normal(scale=scale, size=2 * n) for _ in range(attempts)]
    for start in starts:
        flat = _levenberg_marquardt(n, edges, target, scale, np.asarray(start, float))
        residual = (edge_function(flat.reshape(n, 2), edges) - target) / scale**2
        if np.max(np.abs(residual)) < 1e-9:
            return flat.reshape(n, 2)
    return None


def _levenberg_marquardt(n: int, edges: np.ndarray, target: np.ndarray, scale: float, start: np.ndarray,
                         max_steps: int = 500) -> np.ndarray:
    """Least squares of the scaled squared-distance residuals ``(Phi(p) - d^2) / scale^2`` from
    ``start`` (flat, 2n): Levenberg-Marquardt with the exact Jacobian ``2 R(p) / scale^2``.

    In numpy rather than scipy's ``least_squares`` (which also estimated the Jacobian by finite
    differences): importing scipy.optimize cost every process that reads a configuration 0.6 s
    of start-up. A realisable shape has zero residual, where the steps converge quadratically;
    the damping (on the diagonal of J^T J) keeps the three rigid motions, along which the
    residual does not change, from making the normal equations singular.
    """
    inv = 1.0 / scale**2
    x = start.copy()

    def residual_of(flat: np.ndarray) -> np.ndarray:
        return (edge_function(flat.reshape(n, 2), edges) - target) * inv

    r = residual_of(x)
    cost = float(r @ r)
    damping = 1e-3
    for _ in range(max_steps):
        if cost < 1e-30:
            break
        jac = (2.0 * inv) * rigidity_matrix(x.reshape(n, 2), edges)
        normal = jac.T @ jac
        grad = jac.T @ r
        diag = np.diag(normal).copy() + 1e-12
        while True:
            try:
                step = np.linalg.solve(normal + damping * np.diag(diag), -grad)
            except np.linalg.LinAlgError:
                step = None
            if step is not None:
                trial = x + step
                r_trial = residual_of(trial)
                c_trial = float(r_trial @ r_trial)
                if c_trial < cost:
                    break
            damping *= 4.0
            if damping > 1e12:
                return x  # no step lowers the cost: a local minimum
        small = float(np.linalg.norm(step)) <= 1e-15 * (1.0 + float(np.linalg.norm(x)))
        x, r, cost = trial, r_trial, c_trial
        damping = max(damping / 3.0, 1e-12)
        if small:
            break
    return x


#: Singular values of R(p*) below this fraction of the largest are taken as zero.
RANK_RTOL = 1e-4


@dataclass(frozen=True)
class FormationCheck:
    """Result of :func:`check_formation`: the realised desired shape and its rigidity rank."""

    desired_positions: np.ndarray
    rank: int


def check_formation(
    n: int,
    edges: np.ndarray,
    distances: np.ndarray,
    guess: np.ndarray,
    rng: np.random.Generator,
) -> FormationCheck:
    """Check that (edges, distances) define a minimally and infinitesimally rigid framework.

    Raises
    ------
    RigidityProblem
        naming the edge count, the over-braced edge and its subgraph, the
        unrealisable distances, or the rank deficiency.
    """
    n_edges = edges.shape[0]
    if n < 2:
        raise RigidityProblem("a formation needs at least two robots")
    redundant = laman_redundant_edge(n, edges)
    if redundant is not None:
        k, vertices = redundant
        raise RigidityProblem(
            f"edge {k} over-braces the subgraph of vertices {list(vertices)} "
            "(more than 2k-3 edges among k robots), so the graph is not minimally rigid",
            edge=k,
            vertices=vertices,
        )
    if n_edges != 2 * n - 3:
        raise RigidityProblem(
            f"{n_edges} edges for {n} robots: a minimally rigid graph in the plane has 2n-3 = {2 * n - 3}"
        )
    # Triangle inequality on every triangle of the graph gives a precise message
    # for the commonest unrealisable input before the general solver runs.
    length = {}
    for k, (i, j) in enumerate(edges.tolist()):
        length[frozenset((i, j))] = (k, distances[k])
    for k, (i, j) in enumerate(edges.tolist()):
        for m in range(n):
            a, b = length.get(frozenset((i, m))), length.get(frozenset((j, m)))
            if m in (i, j) or a is None or b is None:
                continue
            sides = sorted([distances[k], a[1], b[1]])
            if sides[2] > sides[0] + sides[1] + 1e-12:
                raise RigidityProblem(
                    f"distances of edges {sorted([k, a[0], b[0]])} violate the triangle inequality",
                    edge=k,
                    vertices=tuple(sorted({i, j, m})),
                )
    desired = realise_distances(n, edges, distances, guess, rng)
    if desired is None:
        raise RigidityProblem("the desired distances cannot be realised in the plane")
    # The realisation is a least-squares solution (residual < 1e-9 of scale^2), so a flat shape
    # comes back flat only to about 1e-7 of its size: an absolute 1e-8 tolerance let collinear
    # triangles such as d = [2, 1, 1] through with rank 3. Singular values below 1e-4 of the
    # largest count as zero (such a shape is, at best, hopelessly ill-conditioned).
    singular = np.linalg.svd(rigidity_matrix(desired, edges), compute_uv=False)
    rank = int(np.sum(singular > RANK_RTOL * singular[0]))
    if rank != 2 * n - 3:
        raise RigidityProblem(
            f"the desired shape is not infinitesimally rigid: rank R(p*) = {rank}, expected {2 * n - 3}"
        )
    return FormationCheck(desired, rank)


# ------------------------------------------------------------------ rigidity along a run

#: Formations with at most this many edges get their eigenvalues from one batched dense solve
#: (about 140 us per configuration at 64 edges); larger ones from a sparse shift-invert Lanczos
#: per configuration (about 0.4 ms at 197 edges, 3.5 ms at 1997), which never calls a threaded
#: dense LAPACK routine (a 197 x 197 dense eigensolve takes 40 ms when OpenBLAS threads
#: compete for a loaded 2-core machine, against 1.7 ms on one thread).
DENSE_EIG_MAX_EDGES = 64
#: Lanczos vectors of the sparse solve: ARPACK's default for one eigenvalue is 20; 6 take a third
#: less time (1.96 against 2.90 ms at 197 edges, 13.3 against 19.3 ms at 1997) to the same
#: eigenvalue (within 1e-14 of the dense solve's at 197 edges)
ARPACK_NCV = 6
#: A sparse formation whose R R^T, its edges renumbered by reverse Cuthill-McKee, has at most this
#: many off-diagonals gets a band Cholesky factorisation, a wider one SuperLU's sparse LU (whose
#: fill-reducing order wins once the band fills up). Band against LU per eigenvalue on this
#: machine: grid100 (26 off-diagonals) 0.41 against 1.12 ms, a 300-robot grid (57) 0.89 against
#: 2.70, a 1,000-robot grid (99) 3.5 against 8.7.
BANDED_MAX_BANDWIDTH = 128


class RigidityGram:
    """R(p) R(p)^T of a formation and its smallest eigenvalue, for many configurations at once.

    Row k of R (eq. 2) holds the edge vector p_k = p_i - p_j at vertex i and -p_k at vertex j,
    so ``(R R^T)_km = (D D^T)_km (p_k . p_m)`` with D the oriented incidence matrix (l, n): the
    sign pattern ``D D^T`` is fixed by the graph, and only the Gram matrix of the edge vectors
    changes along a run. For a minimally rigid graph (l = 2n - 3) R R^T is l x l and positive
    definite exactly when the framework is infinitesimally rigid (Lemma 3); its smallest
    eigenvalue is the smallest non-zero eigenvalue of R^T R (whose three zeros are the rigid
    motions of the plane), and it falls to 0 as the framework flattens (e.g. towards collinear).

    Parameters
    ----------
    n : number of robots.
    edges : (l, 2) int array of robot indices.
    """

    def __init__(self, n: int, edges: np.ndarray) -> None:
        self.n = int(n)
        self.edges = np.asarray(edges, int)
        n_edges = self.edges.shape[0]
        self.n_edges = n_edges
        self.dense = n_edges <= DENSE_EIG_MAX_EDGES
        if self.dense:  # numpy only: scipy (0.6 s of a process's start-up) is for large graphs
            incidence = np.zeros((n_edges, self.n))
            incidence[np.arange(n_edges), self.edges[:, 0]] = 1.0
            incidence[np.arange(n_edges), self.edges[:, 1]] = -1.0
            self._sign_matrix = incidence @ incidence.T
        else:
            # imported here, with the formation, not at the first eigenvalue: that import (0.2 s)
            # fell inside the first ticks of a run and made them late
            import scipy.sparse as sparse
            import scipy.sparse.linalg  # noqa: F401
            from scipy.sparse.csgraph import reverse_cuthill_mckee

            rows = np.repeat(np.arange(n_edges), 2)
            incidence = sparse.csr_matrix((np.tile([1.0, -1.0], n_edges), (rows, self.edges.reshape(-1))),
                                          shape=(n_edges, self.n))
            signs = (incidence @ incidence.T).tocoo()
            # the entries in the order of R R^T's compressed columns, and that structure, kept:
            # each eigenvalue builds its matrix from the values alone (a COO -> CSC conversion
            # per call was a sixth of the solve)
            csc = sparse.csc_matrix((np.arange(1.0, signs.nnz + 1.0), (signs.row, signs.col)),
                                    shape=(n_edges, n_edges))
            order = csc.data.astype(np.int64) - 1
            self._rows, self._cols, self._signs = signs.row[order], signs.col[order], signs.data[order]
            self._indices, self._indptr = csc.indices.copy(), csc.indptr.copy()
            # the edges renumbered by reverse Cuthill-McKee (fixed with the graph) put R R^T in a
            # band: 26 off-diagonals at grid100 (38 in the configuration's order), which LAPACK's
            # band Cholesky factorises and solves with in a third of SuperLU's time (the
            # eigenvalues are the matrix's in any numbering; ARPACK's start, all ones, is too)
            rank = np.empty(n_edges, np.int64)
            rank[reverse_cuthill_mckee(signs.tocsr(), symmetric_mode=True)] = np.arange(n_edges)
            upper = rank[signs.row] <= rank[signs.col]
            at_row, at_col = rank[signs.row[upper]], rank[signs.col[upper]]
            self.bandwidth = int(np.max(at_col - at_row))
            self.banded = self.bandwidth <= BANDED_MAX_BANDWIDTH
            if self.banded:  # LAPACK's upper band storage: A[i, j] (i <= j) at ab[bandwidth + i - j, j]
                self._band_rows, self._band_cols = signs.row[upper], signs.col[upper]
                self._band_signs = signs.data[upper]
                self._band_at = (self.bandwidth + at_row - at_col) * n_edges + at_col
        self._v0 = np.ones(n_edges)  # ARPACK's start vector: fixed, so a result never depends on call history

    def edge_vectors(self, positions: np.ndarray) -> np.ndarray:
        """p_k of every edge: positions (m, n, 2) [m] -> (m, l, 2)."""
        positions = np.asarray(positions, float)
        return positions[:, self.edges[:, 0]] - positions[:, self.edges[:, 1]]

    def matrices(self, positions: np.ndarray) -> np.ndarray:
        """R R^T of every configuration: positions (m, n, 2) [m] -> (m, l, l) [m^2]."""
        p = self.edge_vectors(positions)
        if self.dense:
            sign = self._sign_matrix
        else:
            sign = np.zeros((self.n_edges, self.n_edges))
            np.add.at(sign, (self._rows, self._cols), self._signs)
        return sign * np.einsum("mkc,mjc->mkj", p, p)

    def min_eigenvalue(self, positions: np.ndarray) -> np.ndarray:
        """lambda_min(R R^T) of every configuration: positions (m, n, 2) [m] -> (m,) [m^2].

        Non-finite positions give NaN.
        """
        positions = np.asarray(positions, float)
        m = positions.shape[0]
        out = np.full(m, np.nan)
        ok = np.isfinite(positions).all(axis=(1, 2))
        if not ok.any():
            return out
        if self.dense:
            out[ok] = np.linalg.eigvalsh(self.matrices(positions[ok]))[:, 0]
            return out
        p = self.edge_vectors(positions)
        for k in np.flatnonzero(ok):
            out[k] = self._sparse_min(p[k])
        return out

    def _sparse_min(self, p: np.ndarray) -> float:
        if self.banded:
            value = self._banded_min(p)
            if value is not None:
                return value
        import scipy.sparse as sparse
        import scipy.sparse.linalg as sparse_linalg

        vals = self._signs * np.einsum("kc,kc->k", p[self._rows], p[self._cols])
        gram = sparse.csc_matrix((vals, self._indices, self._indptr), shape=(self.n_edges, self.n_edges))
        try:
            # shift-invert at 0 through the factorisation eigsh would make itself (splu of the
            # matrix, default options: the same numbers), without its wrapper's per-solve copies
            # (an eighth of a solve)
            lu = sparse_linalg.splu(gram)
            inverse = sparse_linalg.LinearOperator(gram.shape, matvec=lu.solve, dtype=float)
            w = sparse_linalg.eigsh(gram, k=1, sigma=0.0, which="LM", v0=self._v0, ncv=ARPACK_NCV, OPinv=inverse,
                                    return_eigenvectors=False)
            return float(w[0])
        except (RuntimeError, sparse_linalg.ArpackError):  # singular (exactly flat) or no convergence
            return float(np.linalg.eigvalsh(gram.toarray())[0])

    def _banded_min(self, p: np.ndarray) -> float | None:
        """:meth:`_sparse_min` through the band Cholesky factor of R R^T in the RCM numbering;
        None when the matrix is not positive definite (flat, or rounding at the edge of it) or
        ARPACK does not converge (the sparse LU path, and its dense fallback, take over)."""
        import scipy.sparse.linalg as sparse_linalg
        from scipy.linalg import lapack

        size, b = self.n_edges, self.bandwidth
        vals = self._band_signs * np.einsum("kc,kc->k", p[self._band_rows], p[self._band_cols])
        band = np.zeros((b + 1, size))
        band.flat[self._band_at] = vals
        factor, info = lapack.dpbtrf(band)
        if info != 0:
            return None

        def solve(x: np.ndarray) -> np.ndarray:
            return lapack.dpbtrs(factor, x)[0]

        inverse = sparse_linalg.LinearOperator((size, size), matvec=solve, dtype=float)
        try:  # (in shift-invert mode ARPACK reads only the shape and type of its matrix argument)
            w = sparse_linalg.eigsh(inverse, k=1, sigma=0.0, which="LM", v0=self._v0, ncv=ARPACK_NCV,
                                    OPinv=inverse, return_eigenvectors=False)
        except sparse_linalg.ArpackError:
            return None
        return float(w[0])


@dataclass(frozen=True)
class RigidityMonitorParams:
    """``controller.rigidity_monitor``: flag a run whose lambda_min(R R^T) falls below
    ``min_fraction`` of its value at the start (0 < min_fraction < 1; default 0.25)."""

    min_fraction: float = 0.25


def parse_rigidity_monitor(value: Any, path: str = "controller.rigidity_monitor") -> RigidityMonitorParams:
    """Validate the ``controller.rigidity_monitor`` block (absent/null: the defaults)."""
    if value is None:
        return RigidityMonitorParams()
    if not isinstance(value, Mapping):
        raise ConfigError(path, "expected a mapping {min_fraction}", value)
    check_keys(value, ("min_fraction",), path)
    fraction = value.get("min_fraction", RigidityMonitorParams.min_fraction)
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not 0.0 < float(fraction) < 1.0:
        raise ConfigError(f"{path}.min_fraction", "expected a number between 0 and 1 (exclusive)", fraction)
    return RigidityMonitorParams(float(fraction))
