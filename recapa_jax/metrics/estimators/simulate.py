"""Synthetic error logs with known EPR / PAC (tests, benchmarks, sanity checks).

A two-state Markov error chain with ``P(e_{t+1}=1 | e_t=1) = a`` and
``P(e_{t+1}=1 | e_t=0) = b`` has ``k``-step transition matrix with second
eigenvalue ``lambda = a - b``, so

    P^k(1, 1) = pi + (1 - pi) lambda^k,   P^k(0, 1) = pi (1 - lambda^k),
    EPR_k = P^k(1, 1) - P^k(0, 1) = (a - b)^k,        pi = b / (1 - a + b).
"""

from __future__ import annotations

import numpy as np

__all__ = ["markov_case_rate", "markov_control_rate", "markov_epr", "simulate_markov_errors"]


def _chain(a, b, lags) -> tuple[float, float, np.ndarray]:
    """``(pi, lambda, lambda^k [K])`` of the chain."""
    for name, v in (("a", a), ("b", b)):
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"{name} = {v} is not a probability")
    lam = float(a) - float(b)
    pi = float(b) / (1.0 - lam) if lam < 1 else 1.0
    return pi, lam, lam ** np.asarray(lags, dtype=np.float64)


def markov_epr(a: float, b: float, lags) -> np.ndarray:
    """Analytic ``EPR_k = (a - b)^k`` for lags ``[K]``."""
    return _chain(a, b, lags)[2]


def markov_case_rate(a: float, b: float, lags) -> np.ndarray:
    """Analytic ``q(k) = P^k(1, 1)`` for lags ``[K]``."""
    pi, _, lam_k = _chain(a, b, lags)
    return pi + (1.0 - pi) * lam_k


def markov_control_rate(a: float, b: float, lags) -> np.ndarray:
    """Analytic ``P^k(0, 1)`` for lags ``[K]``."""
    pi, _, lam_k = _chain(a, b, lags)
    return pi * (1.0 - lam_k)


def simulate_markov_errors(
    n_episodes: int, length: int, a, b, *, p0=None, lengths=None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Simulate a two-state Markov error chain per episode: ``(errors [E, T] bool,
    lengths [E] int64)`` for ``E = n_episodes``, ``T = length``.

    ``a = P(e_{t+1}=1 | e_t=1)``, ``b = P(e_{t+1}=1 | e_t=0)`` and ``p0 = P(e_0 = 1)``
    (default ``b``) are scalars or ``[E]`` (per-episode chains); ``lengths [E]``
    (default all ``T``) leaves the steps beyond False.
    """
    E, T = int(n_episodes), int(length)
    rng = np.random.default_rng(seed)
    a = np.broadcast_to(np.asarray(a, dtype=np.float64), (E,))
    b = np.broadcast_to(np.asarray(b, dtype=np.float64), (E,))
    p0 = b if p0 is None else np.broadcast_to(np.asarray(p0, dtype=np.float64), (E,))
    u = rng.random((E, T), dtype=np.float32)
    e = np.zeros((E, T), dtype=bool)
    if T:
        e[:, 0] = u[:, 0] < p0
    a32, b32 = a.astype(np.float32), b.astype(np.float32)
    for t in range(1, T):
        e[:, t] = u[:, t] < np.where(e[:, t - 1], a32, b32)
    if lengths is None:
        L = np.full(E, T, dtype=np.int64)
    else:
        L = np.asarray(lengths, dtype=np.int64)
        if L.shape != (E,) or L.min(initial=0) < 0 or L.max(initial=0) > T:
            raise ValueError(f"lengths must be [E]={E} ints in [0, {T}]")
        e &= np.arange(T)[None, :] < L[:, None]
    return e, L
