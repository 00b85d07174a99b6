"""Elimination of a linearized calibration graph in time order, chunk by chunk.

The graph is a chain of keyframe variables (X, V, B, S, EA, EP, EV of keyframe k) tied to
a few global variables (the calibration C, the reference IMU bias RB, the mounting M) that
sit in every clique. Each chunk's variables that no later factor uses are eliminated (QR,
multifrontal) onto the separator they share with what follows: the globals and the chunk's
last keyframes. The separator's factors are carried into the next chunk; the chunk's
conditionals are kept for back-substitution. What remains after the last chunk is a small
graph on the separator, which gives the globals' exact marginals (everything else has been
eliminated from it). The arithmetic is the batch solve's in another order: the solution
equals a whole-graph QR solve to round-off.

Memory: the conditionals, copied out at their own size (R and S, ~15 x 61 numbers, 7 kB
per keyframe; gtsam's QR conditionals keep the whole eliminated block, ~35 kB) into a
file-backed arena (memscal.graph.stream_buffer.MappedArena: resident while written and
while back-substituted, one chunk at a time), and one chunk's factors, not iSAM2's tree
with its cached separator factors (~180 kB per keyframe with the globals in every
clique); time: one partial elimination per chunk instead of an
iSAM2 update, about 0.2 ms per keyframe.

Public names: ChunkedElimination, chunk_plan, keyframe_of, kind_of, solve_linear,
GLOBAL_KEYS.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import gtsam
import numpy as np

from memscal.errors import MemscalError
from memscal.graph import factors as fx
from memscal.graph.stream_buffer import MappedArena

#: The variables not indexed by a keyframe, eliminated last.
GLOBAL_KEYS = frozenset((fx.C_KEY, fx.RB_KEY, fx.M_KEY))
_INDEX_MASK = (1 << 56) - 1      # a gtsam Symbol: character in the top byte, index below


def keyframe_of(key: int) -> int | None:
    """The keyframe index of a variable (gtsam Symbol index), None for a global one."""
    return None if key in GLOBAL_KEYS else key & _INDEX_MASK


def kind_of(key: int) -> int:
    """The kind of a variable: its gtsam Symbol letter (X, V, B, ... as a character code)."""
    return key >> 56


class ChunkedElimination:
    """Forward elimination of a graph fed chunk by chunk (``add``), then the separator's
    solve and back-substitution (``solve``). ``add`` refuses a factor on a variable that an
    earlier chunk already eliminated: the caller's keep rule was wrong, and the result would
    silently drop that information."""

    def __init__(self):
        self.carried = gtsam.GaussianFactorGraph()
        self._chunks: list[list[_Clique]] = []      # each chunk's cliques, root first
        self._size_of_kind: dict[int, int] = {}     # Symbol letter -> variable size
        self._eliminated: set[int] = set()
        self._separator: tuple | None = None
        self._arena = MappedArena()

    def add(self, factors: gtsam.GaussianFactorGraph, keep: Callable[[int], bool]) -> None:
        """Join ``factors`` with the carried separator and eliminate every variable for
        which keep(key) is false (in keyframe order); the rest is carried on."""
        keys = set(factors.keyVector())
        early = keys & self._eliminated
        if early:
            raise MemscalError(f"internal error: a factor of a later chunk uses "
                               f"{len(early)} variable(s) already eliminated, e.g. "
                               f"{gtsam.DefaultKeyFormatter(next(iter(early)))}")
        graph = gtsam.GaussianFactorGraph()
        graph.push_back(self.carried)
        graph.push_back(factors)
        keys |= set(self.carried.keyVector())
        gone = sorted((k for k in keys if not keep(k)),
                      key=lambda k: (keyframe_of(k) or 0, k))
        if not gone:
            self.carried = graph
            return
        ordering = gtsam.Ordering()
        for k in gone:
            ordering.push_back(k)
        tree, self.carried = graph.eliminatePartialMultifrontal(ordering, gtsam.EliminateQR)
        self._eliminated.update(gone)
        self._separator = None
        self._chunks.append(self._compact(tree, gone))
        self._arena.release()

    def separator(self) -> tuple[gtsam.VectorValues, Callable[[int], np.ndarray]]:
        """The carried variables' solution given everything added so far, and a function
        giving one carried variable's marginal covariance: the separator eliminated (QR)
        with that variable last, whose own conditional R then holds its marginal
        information (gtsam's BayesTree.marginalCovariance factors by Cholesky, which meets
        indeterminate systems here, e.g. the biases at a standstill)."""
        if self._separator is None:
            graph = self.carried
            ordering = gtsam.Ordering.ColamdGaussianFactorGraph(graph)
            solution = graph.eliminateMultifrontal(ordering, gtsam.EliminateQR).optimize()
            marginals: dict[int, np.ndarray] = {}

            def marginal(key: int) -> np.ndarray:
                if key not in marginals:
                    last = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(
                        graph, [key])
                    net = graph.eliminateSequential(last, gtsam.EliminateQR)
                    marginals[key] = _conditional_covariance(net.back())
                return marginals[key]
            self._separator = (solution, marginal)
        return self._separator

    def covariance(self, key: int) -> np.ndarray:
        """A carried variable's marginal covariance given everything added so far."""
        if key in self._eliminated:
            raise KeyError(f"{gtsam.DefaultKeyFormatter(key)} was eliminated: keep it to "
                           "have its marginal")
        return self.separator()[1](key)

    def _compact(self, tree: gtsam.GaussianBayesTree, gone: list[int]) -> list[_Clique]:
        """A chunk's cliques (the tree's frontals ``gone``, in elimination order), root
        first, copied out of gtsam. A variable's size is its kind's (the Symbol letter:
        every X is 6, every V 3, ...), learnt from the first clique that has one by
        solving it given the separator; R's rows and S's columns check the sizes."""
        out: list[_Clique] = []
        done: set[int] = set()
        for k in reversed(gone):
            cond = tree[k].conditional()
            first = cond.firstFrontalKey()
            if first in done:
                continue
            done.add(first)
            keys = list(cond.keys())
            r, sm = np.array(cond.R()), np.array(cond.S())
            sizes = self._sizes(keys, r.shape[0], sm.shape[1])
            if sizes is None:
                self._learn_sizes(cond, keys)
                sizes = self._sizes(keys, r.shape[0], sm.shape[1])
                if sizes is None:
                    raise MemscalError("internal error: the sizes of a clique's variables "
                                       f"do not add up ({gtsam.DefaultKeyFormatter(first)})")
            n, offsets = sizes
            out.append(_Clique(keys[:n], offsets, keys[n:], self._arena, r, sm,
                               np.array(cond.d())))
        return out

    def _learn_sizes(self, cond: gtsam.GaussianConditional, keys: list[int]) -> None:
        """The sizes of a clique's kinds, from solving it: its parents are of kinds already
        known (zeros of that size) or carried (the separator's solution)."""
        size = self._size_of_kind
        given = gtsam.VectorValues()
        sep = None
        unknown = set()          # frontals of a kind not seen yet
        for k in keys:
            if kind_of(k) in size:
                continue
            if sep is None:
                sep = self.separator()[0]
            if sep.exists(k):
                size[kind_of(k)] = sep.at(k).size
            else:
                unknown.add(k)
        for k in keys:
            if k not in unknown:
                given.insert(k, np.zeros(size[kind_of(k)]))
        solved = cond.solve(given)
        for k in keys:
            if solved.exists(k):
                size[kind_of(k)] = solved.at(k).size

    def _sizes(self, keys: list[int], rows: int, cols: int):
        """(number of frontals, their offsets) of a clique with R of ``rows`` and S of
        ``cols``, from the sizes of its kinds; None where a kind is not known yet or the
        sizes do not add up."""
        size = self._size_of_kind
        if any(kind_of(k) not in size for k in keys):
            return None
        offsets = [0]
        for k in keys:
            if offsets[-1] == rows:
                break
            offsets.append(offsets[-1] + size[kind_of(k)])
        n = len(offsets) - 1
        if offsets[-1] != rows or sum(size[kind_of(k)] for k in keys[n:]) != cols:
            return None
        return n, offsets

    def solve(self, release: bool = False) -> gtsam.VectorValues:
        """Every variable's solution: the separator's, then each chunk's conditionals
        back-substituted, the last chunk first; ``release``: the conditionals are dropped
        as they are used (the separator and its marginals stay)."""
        out = gtsam.VectorValues(self.separator()[0])
        chunks = self._chunks if release else list(self._chunks)
        while chunks:
            chunk = chunks.pop()
            for c in chunk:
                # the parents' solution read back from the result: held once (~0.35 kB
                # per keyframe), not also in a dict of numpy arrays
                r, sm, d = c.rsd()
                rhs = d - sm @ np.concatenate([out.at(k) for k in c.parents]) if c.parents else d
                sol = np.linalg.solve(r, rhs)        # R is upper triangular: no pivoting
                for k, a, b in zip(c.frontals, c.offsets[:-1], c.offsets[1:], strict=True):
                    out.insert(k, sol[a:b])
            self._arena.release()
        return out


class _Clique:
    """One clique's conditional R x_f = d - S x_p, at its own size (gtsam's QR conditional
    keeps a view into the whole block it was eliminated from, 4-5 times as large), its
    numbers [R | S | d] in ``arena``."""

    __slots__ = ("arena", "frontals", "handle", "offsets", "parents", "shape")

    def __init__(self, frontals, offsets, parents, arena: MappedArena, r, s, d):
        self.frontals, self.offsets, self.parents = frontals, offsets, parents
        self.arena = arena
        n = r.shape[1]
        self.shape = (r.shape[0], n + s.shape[1] + 1)
        self.handle, block = arena.allocate(self.shape)
        block[:, :n], block[:, n:-1], block[:, -1] = r, s, d

    def rsd(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Views of R, S and d in the arena (one read of the block)."""
        block = self.arena.get(self.handle, self.shape)
        n = self.shape[0]
        return block[:, :n], block[:, n:-1], block[:, -1]


def _conditional_covariance(cond: gtsam.GaussianConditional) -> np.ndarray:
    """The covariance of a conditional's frontal variables given its parents, (R^T R)^-1
    with R's rows scaled by their noise sigmas where they are not unit (the last
    conditional of a sequential elimination: the marginal of its frontals)."""
    r_inv = np.linalg.inv(cond.R())
    model = cond.get_model()
    if model is not None:
        r_inv = r_inv * model.sigmas()
    return r_inv @ r_inv.T


def chunk_plan(factor_keys: Iterable[Iterable[int]], chunk_keyframes: int
               ) -> tuple[list[list[int]], dict[int, int]]:
    """For a graph's factors (their keys, in graph order): the factors of each chunk (a
    factor belongs to the chunk of its latest keyframe; factors on globals alone to the
    first) and the last chunk that uses each keyframe variable."""
    chunk_of: list[int] = []
    last: dict[int, int] = {}
    for keys in factor_keys:
        local = [k for k in keys if k not in GLOBAL_KEYS]
        c = max(map(keyframe_of, local)) // chunk_keyframes if local else 0
        chunk_of.append(c)
        for k in local:
            if last.get(k, -1) < c:
                last[k] = c
    by_chunk: list[list[int]] = [[] for _ in range(max(chunk_of, default=0) + 1)]
    for i, c in enumerate(chunk_of):
        by_chunk[c].append(i)
    return by_chunk, last


def solve_linear(graph, chunk_keyframes: int,
                 plan: tuple[list[list[int]], dict[int, int]] | None = None,
                 marginal_keys: Iterable[int] = (), values: gtsam.Values | None = None
                 ) -> tuple[gtsam.VectorValues, Callable[[int], np.ndarray]]:
    """Solve a linear graph chunk by chunk (QR): a GaussianFactorGraph, or with ``values``
    a NonlinearFactorGraph linearized there one chunk at a time (the whole linearization
    is never held). Returns (solution, a function giving the marginal covariance of a
    global variable or of one of ``marginal_keys``, which are carried to the end for it).
    ``plan``: chunk_plan of the graph's factors, where already made (every linearization
    of one nonlinear graph has the same keys). The conditionals are dropped once solved:
    the function holds only the separator."""
    if plan is None:
        plan = chunk_plan((graph.at(i).keys() for i in range(graph.size())),
                          chunk_keyframes)
    by_chunk, last = plan
    held = set(marginal_keys) | GLOBAL_KEYS
    elim = ChunkedElimination()
    for c, idx in enumerate(by_chunk):
        part = gtsam.GaussianFactorGraph() if values is None else gtsam.NonlinearFactorGraph()
        for i in idx:
            part.push_back(graph.at(i))
        elim.add(part if values is None else part.linearize(values),
                 lambda k, c=c: k in held or last.get(k, c + 1) > c)
    return elim.solve(release=True), elim.covariance
