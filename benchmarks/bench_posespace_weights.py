"""k-NN pose weights (eq. 5) for many queries at once against a naive per-query loop.

100 examples and 10,000 query poses, as when a farm evaluates a take's frames: ``knn_weights`` on the whole
``(Q, n)`` distance matrix at once versus eq. 5 read literally, one query at a time (sort, the k nearest,
``1/D_i - 1/D_t``, normalise), on the same distances. Both results are compared. Also times
``pose_distances`` for the same sizes with shoulder features (two quaternion joints).

    .venv/bin/python -m benchmarks.bench_posespace_weights    # prints the result as JSON

``run()`` returns ``knn_queries_per_second``, ``naive_queries_per_second`` and ``ratio_vs_naive_loop`` (ours
over the loop's; > 1 is faster), plus the details.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import numpy as np

from pipeline.core.posespace import DEFAULT_K, knn_weights, pose_distances, pose_features


def naive_knn_weights(distances: np.ndarray, k: int = DEFAULT_K) -> np.ndarray:
    """Eq. 5 one query at a time: the baseline (and a reference for the same definition, D_t the (k+1)-th)."""
    out = np.zeros_like(distances)
    for q, d in enumerate(distances):
        if (d == 0.0).any():
            out[q] = d == 0.0
            out[q] /= out[q].sum()
            continue
        order = np.argsort(d)
        d_t = d[order[k]] if len(d) > k else np.inf
        near = order[:k]
        out[q, near] = 1.0 / d[near] - 1.0 / d_t
        out[q] /= out[q].sum()
    return out


def _best_seconds(fn: Callable[[], object], repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(n_examples: int = 100, n_queries: int = 10_000, k: int = DEFAULT_K) -> dict:
    """Measure; the best of several repeats for the vectorised calls, one run of the loop."""
    rng = np.random.default_rng(0)
    quats = rng.standard_normal((n_examples + n_queries, 2, 4))
    examples, queries = pose_features(quats[:n_examples]), pose_features(quats[n_examples:])
    distances = pose_distances(queries, examples)

    ours = _best_seconds(lambda: knn_weights(distances, k), 5)
    t0 = time.perf_counter()
    reference = naive_knn_weights(distances, k)
    naive = time.perf_counter() - t0
    dist_seconds = _best_seconds(lambda: pose_distances(queries, examples), 3)
    return {
        "knn_queries_per_second": n_queries / ours,
        "naive_queries_per_second": n_queries / naive,
        "ratio_vs_naive_loop": naive / ours,
        "knn_seconds": ours,
        "naive_seconds": naive,
        "max_abs_difference": float(np.abs(knn_weights(distances, k) - reference).max()),
        "pose_distances_seconds": dist_seconds,
        "pose_distances_pairs_per_second": n_queries * n_examples / dist_seconds,
        "n_examples": n_examples,
        "n_queries": n_queries,
        "k": k,
    }


if __name__ == "__main__":
    result = run()
    print(json.dumps(result, indent=2))
    print(f"ratio vs naive per-query loop: {result['ratio_vs_naive_loop']:.1f}")
