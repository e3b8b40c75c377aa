"""Compiled (numba) loops of the feature-training iteration (`lego.indicator`, `lego.feature_losses`,
`lego.features`).

A pair batch holds a few hundred thousand pixel pairs and is drawn every iteration, so the integer
work on it (turning pattern-pair numbers into pixel pairs, ordering the pairs by pixel, spreading
the per-group supervision over the pairs) is a single pass each here instead of a chain of numpy /
torch passes over ``[B]`` arrays; these kernels are pure functions of their inputs, bit for bit the
vectorised code they replace. `adam_rows` is the lazy Adam step on the gathered entries, in place,
without the gather / scatter copies of the state; `gather_rows` / `scatter_rows` render features from
the top-K contributions and take their gradient. Compiled once per machine (``cache=True``: about
4 s the first time on 2 cores, 0.4 s to load afterwards) and run without the GIL (the pair draws run
on a worker thread, `lego.features._Prefetcher`).

Measured on the default scene (``bench/bench_features.py --speed-only``, 2 cores), these kernels and
the batch's runs of known sign (`lego.indicator.PairBatch`) against the numpy / torch passes they
replace: a draw (pixels, pair batch, indices) 40 -> 23 ms, a step 35 -> 21 ms, an
iteration of the training loop (draws prefetched) 39.4 -> 24.5 ms.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from lego.errors import ConfigError

__all__ = [
    "adam_rows", "counting_sort", "expand_pairs", "gather_columns", "gather_rows", "order_by_j", "positive_counts",
    "scatter_rows",
]


@njit(cache=True, nogil=True)
def _expand(groups, count, picks, every, ga, gb, start, size, order, shift, out, at):
    """Write the pixel pairs of pattern pairs `groups` into ``out_*[at:]``: all of them in group
    order (`every`), or the `picks`, numbers among the concatenated pairs of `groups`, packed as
    ``i | j << shift | group << 2 shift`` (i < j). Returns the next free position.

    Pair r of pattern pair ``(a, b) = (ga[g], gb[g])`` joins the pixels at positions ``start[.] +
    offset`` of `order` (the pixels sorted by pattern): a < b, the product ``size[a] x size[b]``
    row-major, ``r = c size[b] + e``; a == b, the unordered pair (c, d), c < d, ``r = d (d - 1) / 2
    + c``. The picks invert the numbering with a float quotient or root, exact after its integer
    correction for r < 2^52 (written inline: as a function call it costs 4x).
    """
    if every:
        for w in range(groups.shape[0]):
            g = groups[w]
            a, b = ga[g], gb[g]
            for c in range(size[a]):
                x = order[start[a] + c]
                for e in range(size[b] if a != b else c):  # a == b: the pairs (e, c), e < c
                    y = order[start[b] + e]
                    out[at] = min(x, y) | max(x, y) << shift | g << 2 * shift
                    at += 1
        return at
    ends = np.empty(groups.shape[0], np.int64)
    total = 0
    for w in range(groups.shape[0]):
        total += count[groups[w]]
        ends[w] = total
    # pair numbers [t << coarse, (t + 1) << coarse) start their group search at first[t]
    coarse = 0
    while (total >> coarse) > 2 * groups.shape[0]:
        coarse += 1
    first = np.empty((total >> coarse) + 1, np.int64)
    w = 0
    for t in range(first.shape[0]):
        while w < groups.shape[0] - 1 and ends[w] <= (t << coarse):
            w += 1
        first[t] = w
    for t in range(picks.shape[0]):
        v = picks[t]
        w = first[v >> coarse]
        while ends[w] <= v:
            w += 1
        g = groups[w]
        r = v - (ends[w] - count[g])
        a, b = ga[g], gb[g]
        if a != b:
            n = size[b]
            c = np.int64(r / n)
            if c * n > r:
                c -= 1
            elif (c + 1) * n <= r:
                c += 1
            x, y = order[start[a] + c], order[start[b] + r - c * n]
        else:
            d = np.int64(math.floor((1.0 + math.sqrt(1.0 + 8.0 * r)) / 2.0))
            if d * (d - 1) // 2 > r:
                d -= 1
            if (d + 1) * d // 2 <= r:
                d += 1
            x, y = order[start[a] + r - d * (d - 1) // 2], order[start[a] + d]
        out[at] = min(x, y) | max(x, y) << shift | g << 2 * shift
        at += 1
    return at


@njit(cache=True, nogil=True)
def counting_sort(keys, bound, values):
    """``(sorted [B], offsets [bound + 1] int64)``: `values` ordered stably by their integer `keys`
    in ``0..bound-1`` (a counting sort) and the CSR offsets of each key's run. Moving one packed
    int64 per pair is cheaper than a permutation followed by a gather per field."""
    offsets = np.zeros(bound + 1, np.int64)
    for b in range(keys.shape[0]):
        offsets[keys[b] + 1] += 1
    for k in range(bound):
        offsets[k + 1] += offsets[k]
    cursor = offsets[:-1].copy()
    out = np.empty_like(values)
    for b in range(keys.shape[0]):
        out[cursor[keys[b]]] = values[b]
        cursor[keys[b]] += 1
    return out, offsets


def order_by_j(i: np.ndarray, j: np.ndarray, group: np.ndarray, n_pixels: int, n_groups: int):
    """The pairs ``(i, j, group)`` in "j order" (by j, stably): ``(to_j [n] int64`` the position of
    each in the given order, ``rows_j [n_pixels + 1]`` int64 CSR offsets of the rows j, ``cols_j [n]``
    int32 its i, ``groups_j [n]`` int64 its group) in one counting sort (fields packed in an int64)."""
    pos_bits, i_bits = _bits(max(i.shape[0], 1)), _bits(n_pixels)
    if pos_bits + i_bits + _bits(n_groups) > 63:
        raise ConfigError(f"{i.shape[0]} pairs of {n_pixels} pixels in {n_groups} groups do not fit the packed "
                          f"pair format (63 bits): sample fewer pixels per iteration")
    packed, rows_j = counting_sort(j, n_pixels, np.arange(i.shape[0]) | i << pos_bits | group << (pos_bits + i_bits))
    cols_j = ((packed >> pos_bits) & ((1 << i_bits) - 1)).astype(np.int32)
    return packed & ((1 << pos_bits) - 1), rows_j, cols_j, packed >> (pos_bits + i_bits)


@njit(cache=True, nogil=True)
def _gather_columns(table, index, out):
    for t in range(table.shape[0]):
        for k in range(table.shape[1]):
            row, dst = table[t, k], out[t, k]
            for b in range(index.shape[0]):
                dst[b] = row[index[b]]


@njit(cache=True, nogil=True)
def _positive_counts(i, j, group, same, out):
    for b in range(i.shape[0]):
        g = group[b]
        for k in range(same.shape[0]):
            if same[k, g]:
                out[k, i[b]] += 1.0
                out[k, j[b]] += 1.0


def positive_counts(i: np.ndarray, j: np.ndarray, group: np.ndarray, same: np.ndarray, n_pixels: int) -> np.ndarray:
    """``[S, n_pixels]`` float32: how many of the pairs ``(i, j)`` with ``same [S, G]`` bool true for
    their group hold each pixel, per level."""
    out = np.zeros((same.shape[0], n_pixels), np.float32)
    _positive_counts(i, j, group, np.ascontiguousarray(same), out)
    return out


def gather_columns(table: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``table[:, :, index]`` for ``table [T, S, G]`` and ``index [B]`` (one pass over the pairs)."""
    out = np.empty((table.shape[0], table.shape[1], index.shape[0]), table.dtype)
    _gather_columns(np.ascontiguousarray(table), index, out)
    return out


def _bits(n: int) -> int:
    return max(1, int(n - 1).bit_length())


def expand_pairs(parts: list[tuple[np.ndarray, np.ndarray | None]], count: np.ndarray, ga: np.ndarray,
                 gb: np.ndarray, start: np.ndarray, size: np.ndarray, order: np.ndarray,
                 n_pixels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, ...]]:
    """The pixel pairs ``(i, j, group)`` (int64, i < j) of pattern-pair sets, set after set, each
    set's run sorted by i (stably), and the run lengths.

    parts: ``(groups, picks)`` per set, in order: `groups` the pattern pairs of the set, `picks`
    None for all their pixel pairs, else numbers among them (their pairs concatenated in `groups`
    order); count: pixel pairs of every pattern pair; ga / gb: its patterns; start / size: each
    pattern's run in `order`, the pixels sorted by pattern.
    """
    shift = _bits(n_pixels)
    if 2 * shift + _bits(count.shape[0]) > 63:
        raise ConfigError(f"{n_pixels} pixels and {count.shape[0]} pattern pairs do not fit the packed pair "
                          f"format (63 bits): sample fewer pixels per iteration")
    runs = tuple(int(count[g].sum()) if picks is None else int(picks.shape[0]) for g, picks in parts)
    packed, at = np.empty(sum(runs), np.int64), 0
    for groups, picks in parts:
        at = _expand(groups.astype(np.int64), count, np.empty(0, np.int64) if picks is None else picks,
                     picks is None, ga, gb, start, size, order, shift, packed, at)
    mask = (1 << shift) - 1
    run = np.repeat(np.arange(len(runs), dtype=np.int64), runs)
    packed, _ = counting_sort(run << shift | packed & mask, len(runs) << shift, packed)  # by (run, i)
    return packed & mask, (packed >> shift) & mask, packed >> 2 * shift, runs


@njit(cache=True, nogil=True)
def _adam(f, m, v, steps, entries, grad, lr, beta1, beta2, eps):
    d = f.shape[1]
    for e in range(entries.shape[0]):
        r = entries[e]
        t = steps[r] + 1
        steps[r] = t
        bias1 = 1.0 - beta1 ** t
        bias2 = 1.0 - beta2 ** t
        for c in range(d):
            g = grad[e, c]
            m[r, c] = beta1 * m[r, c] + (1.0 - beta1) * g
            v[r, c] = beta2 * v[r, c] + (1.0 - beta2) * g * g
            f[r, c] -= lr * (m[r, c] / bias1) / (math.sqrt(v[r, c] / bias2) + eps)


def adam_rows(f: np.ndarray, m: np.ndarray, v: np.ndarray, steps: np.ndarray, entries: np.ndarray,
              grad: np.ndarray, lr: float, beta1: float, beta2: float, eps: float) -> None:
    """One Adam step, in place, on the rows `entries` (distinct) of ``f, m, v [R, d]`` float32 and
    ``steps [R]`` int32 with gradient ``grad [E, d]``: ``m = b1 m + (1 - b1) g``, ``v = b2 v + (1 -
    b2) g^2``, ``f -= lr m_hat / (sqrt(v_hat) + eps)`` with each row's own bias corrections ``1 -
    b^t`` (Kingma & Ba 2015, Alg. 1); the arithmetic is float64, the state float32."""
    _adam(f, m, v, steps, entries, np.ascontiguousarray(grad, np.float32), lr, beta1, beta2, eps)


@njit(cache=True, nogil=True)
def _gather_rows(features, ids, weights, out):
    for p in range(ids.shape[0]):
        for k in range(ids.shape[1]):
            r = ids[p, k]
            if r >= 0:
                w = weights[p, k]
                for c in range(features.shape[1]):
                    out[p, c] += w * features[r, c]


@njit(cache=True, nogil=True)
def _scatter_rows(grad, ids, weights, out):
    for p in range(ids.shape[0]):
        for k in range(ids.shape[1]):
            r = ids[p, k]
            if r >= 0:
                w = weights[p, k]
                for c in range(grad.shape[1]):
                    out[r, c] += w * grad[p, c]


def gather_rows(features: np.ndarray, ids: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``[P, D]``: ``sum_k weights[p, k] features[ids[p, k]]`` over the ids >= 0 (ids, weights
    ``[P, K]``; `lego.render.contributions.gather_features`)."""
    out = np.zeros((ids.shape[0], features.shape[1]), features.dtype)
    _gather_rows(features, ids, weights, out)
    return out


def scatter_rows(grad: np.ndarray, ids: np.ndarray, weights: np.ndarray, n_rows: int) -> np.ndarray:
    """``[n_rows, D]``, the gradient of `gather_rows` with respect to the features for ``grad [P, D]``."""
    out = np.zeros((n_rows, grad.shape[1]), grad.dtype)
    _scatter_rows(grad, ids, weights, out)
    return out
