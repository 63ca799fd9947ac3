"""Scenario and conformal certificates (docs/method.md §5), float64, numpy/scipy only (no JAX).

``k`` violations among ``n`` i.i.d. samples of a set ``S``. With confidence ``1 - beta``
the unsafe fraction of ``S`` is at most ``eps(k, n, beta)``, the root in ``e`` of

    Q(e) = P(Bin(n, e) <= k) = sum_{i<=k} C(n,i) e^i (1-e)^(n-i) = beta          (Theorem 1)

(one-sided Clopper-Pearson upper limit). The safe fraction of ``S`` is
``Beta(n - k, k + 1)`` and ``Q(e) = I_{1-e}(n - k, k + 1)``, so the ``beta``-quantile of
that law is ``1 - eps`` (Theorem 2, Lemma 1).

Numerics (all float64; ``1 - beta`` and ``1 - betainc`` are never formed). ``log Q`` is
evaluated by an exact log-space binomial sum (~1e-14 relative) when ``k <= 40`` and
``n >= 1e5`` or ``w = 1 - e < 1e-4`` (Boost's complement drifts like ``2e-20 n`` there;
its lower ``betainc`` underflows to 0 in the far tail); else by ``betaincc(k+1, n-k, e)``
(Boost, ~1e-13), or, for ``k > 40, w < 1e-4``, by ``betainc(n-k, k+1, w)`` biased
pessimistically by 1e-9 (it is good to ~1e-10 there). The root is found by safeguarded
Newton in ``logit(e)`` from ``scipy.special.betainccinv`` (itself off by up to 4e-4
relative, e.g. at ``(10, 1000, 1e-300)``), then fixed to the smallest float64 ``e`` with
computed ``log Q(e) <= log(beta) - 1e-13 max(1, |log beta|)``. The margin exceeds the
evaluation errors seen against mpmath, so eps is conservative (true tail <= beta) and
within ~1e-13 relative (or one ulp) of the exact root. Supported: ``1e-300 <= beta < 1``,
counts up to ``2**53``.
"""

from __future__ import annotations

import math
from decimal import Decimal, localcontext
from fractions import Fraction

import numpy as np
from numpy.typing import ArrayLike
from scipy import special as sc

__all__ = [
    "BETA_MIN",
    "PAIRED_INTERVALS",
    "certificate_summary",
    "clopper_pearson_interval",
    "conformal_discard_count",
    "conformal_epsilon",
    "iterative_sample_size",
    "max_violations",
    "min_samples",
    "paired_difference_interval",
    "safe_fraction_cdf",
    "safe_fraction_mean",
    "safe_fraction_params",
    "safe_fraction_pdf",
    "safe_fraction_quantile",
    "scenario_epsilon",
    "wilson_interval",
]

BETA_MIN = 1e-300                     # smallest supported beta (Q stays a normal float64)
_MAX_COUNT = 2 ** 53                  # counts are carried exactly in float64
_SERIES_K = 40                        # k <= 40 and n >= 1e5: exact log-space binomial sum
_SERIES_N = 1e5                       # (Boost's complement drifts ~2e-20 * n in log Q there)
_W_SMALL = 1e-4                       # w = 1 - e below this: evaluate through w
_MARGIN = 1e-13                       # relative safety margin on log beta (see _log_target)
_TINY_W_SLACK = 1e-9                  # pessimistic bias of log Q for k > 40, w < 1e-4
_LOGFACT = np.array([math.log(math.factorial(i)) for i in range(_SERIES_K + 1)])


# ----------------------------------------------------------------------------- validation
def _numeric(name, value, what):
    arr = np.asarray(value)
    if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.integer)
                                  or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{name} must be {what}; got {name}={value!r}")
    return arr


def _counts(name, value):
    arr = _numeric(name, value, "integers (int or integral float)")
    if np.issubdtype(arr.dtype, np.integer) and np.any(arr > _MAX_COUNT):
        raise ValueError(f"{name} must be integers <= 2**53; got {name}={value!r}")
    f = arr.astype(np.float64)
    bad = ~np.isfinite(f) | (f < 0) | (f != np.floor(f)) | (f > _MAX_COUNT)
    if np.any(bad):
        v = f[bad].flat[0] if f.ndim else float(f)
        raise ValueError(f"{name} must be integers with 0 <= {name} <= 2**53 (int or integral "
                         f"float); got {name}={v!r}")
    return f


def _pair(k, n):
    kf, nf = _counts("k", k), _counts("n", n)
    kf, nf = np.broadcast_arrays(kf, nf)
    if np.any(kf > nf):
        i = np.flatnonzero((kf > nf).ravel())[0]
        raise ValueError(f"k must be integers with 0 <= k <= n; got k={kf.flat[i]:.17g} > "
                         f"n={nf.flat[i]:.17g}")
    return kf, nf


def _prob(name, value, lo=0.0, lo_closed=False):
    f = _numeric(name, value, f"a float in ({lo:g}, 1)").astype(np.float64)
    ok = (f >= lo if lo_closed else f > lo) & (f < 1)
    if not np.all(ok):
        v = f[~ok].flat[0] if f.ndim else float(f)
        interval = f"[{lo:g}, 1)" if lo_closed else f"({lo:g}, 1)"
        raise ValueError(f"{name} must be a float in {interval}; got {name}={v!r}")
    return f


def _beta(value):
    return _prob("beta", value, BETA_MIN, lo_closed=True)


def _out(x, *inputs):
    """Python scalar when every input is a scalar, else a numpy array."""
    if all(np.ndim(i) == 0 for i in inputs):
        return x.item() if isinstance(x, np.ndarray) else x
    return x


# ------------------------------------------------------------------ log Q(e) = log P(Bin<=k)
def _log_q(k, n, e, w, log_w):
    """log P(Bin(n, e) <= k) for 0 <= k < n; e, w = 1 - e and log w given separately."""
    out = np.empty(np.shape(e))
    small = (k <= _SERIES_K) & ((n >= _SERIES_N) | (w < _W_SMALL))
    tiny_w = ~small & (w < _W_SMALL)
    boost = ~small & ~tiny_w
    with np.errstate(divide="ignore", invalid="ignore", over="ignore", under="ignore"):
        if np.any(boost):
            out[boost] = np.log(sc.betaincc(k[boost] + 1, n[boost] - k[boost], e[boost]))
        if np.any(tiny_w):  # Boost is good to ~1e-10 here only: bias Q upwards (pessimistic)
            lq = np.log(sc.betainc(n[tiny_w] - k[tiny_w], k[tiny_w] + 1, w[tiny_w]))
            out[tiny_w] = np.where(np.isfinite(lq), lq + _TINY_W_SLACK * np.maximum(1.0, np.abs(lq)), lq)
        if np.any(small):
            ks, ns = k[small][:, None], n[small][:, None]
            i = np.arange(int(ks.max()) + 1, dtype=np.float64)[None, :]
            # log C(n, i) = i log n + sum_{j<i} log1p(-j/n) - log i!  (only i <= k < n used)
            lp = np.log1p(-i[:, :-1] / ns)
            logc = np.concatenate([np.zeros_like(ns), np.cumsum(lp, axis=1)], axis=1)
            lne = np.log(ns * e[small][:, None])      # log(n e): one rounding, not two
            lw = log_w[small][:, None]
            terms = (np.where(i == 0, 0.0, i * lne) + logc - _LOGFACT[None, : i.size]
                     + (ns - i) * lw)
            terms = np.where(i <= ks, terms, -np.inf)
            top = np.max(terms, axis=1, keepdims=True)
            tot = top + np.log(np.sum(np.exp(terms - top), axis=1, keepdims=True))
            out[small] = np.where(np.isneginf(top), -np.inf, tot)[:, 0]
    return out


def _log_q_at_e(k, n, e):
    """Exact-argument evaluation at float64 e (w = 1 - e is exact for e >= 0.5)."""
    w = 1.0 - e
    with np.errstate(divide="ignore"):
        return _log_q(k, n, e, w, np.log1p(-e))


def _solve_logit(k, n, log_b):
    """u ~ logit(e) with log P(Bin(n, e) <= k) = log_b to ~1e-13; 0 <= k < n (floats)."""
    beta = np.exp(log_b)
    with np.errstate(all="ignore"):
        u = sc.logit(sc.betainccinv(k + 1, n - k, beta))
        big = ~(u <= 0)                                  # e > 1/2 or nan: start from w
        if np.any(big):
            u[big] = -sc.logit(sc.betaincinv(n[big] - k[big], k[big] + 1, beta[big]))
        bad = ~np.isfinite(u)
        if np.any(bad):  # scipy's inverse gave nan: crude tail approximations
            kb, nb, lb = k[bad], n[bad], log_b[bad]
            lc = sc.gammaln(nb + 1) - sc.gammaln(kb + 1) - sc.gammaln(nb - kb + 1)
            u_w = -(lb - lc) / (nb - kb)                 # Q ~ C(n,k) w^(n-k), w -> 0
            u_e = sc.logit(np.minimum(0.5, (kb + 1 - lb + np.sqrt(-2 * (kb + 1) * lb)) / nb))
            u[bad] = np.where((kb + 1) / (nb + 1) > 0.5, np.maximum(u_w, 0.0), u_e)
        betaln = sc.betaln(k + 1, n - k)
    lo = np.full(u.shape, -np.inf)   # g(lo) > 0: e too small
    hi = np.full(u.shape, np.inf)    # g(hi) < 0: e too large
    active = np.ones(u.shape, dtype=bool)
    for _ in range(200):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ui, ki, ni, lbi = u[idx], k[idx], n[idx], log_b[idx]
        with np.errstate(all="ignore"):
            g = _log_q(ki, ni, sc.expit(ui), sc.expit(-ui), sc.log_expit(-ui)) - lbi
            lo_i = np.where(g > 0, ui, lo[idx])
            hi_i = np.where(g < 0, ui, hi[idx])
            dg = -np.exp((ki + 1) * sc.log_expit(ui) + (ni - ki) * sc.log_expit(-ui)
                         - betaln[idx] - (g + lbi))
            step = -g / dg
            tol = 1e-13 * np.maximum(1.0, np.abs(ui))
            both = np.isfinite(lo_i) & np.isfinite(hi_i)
            done = (g == 0) | (np.abs(step) <= tol) | (both & (hi_i - lo_i <= tol))
            jump = 2.0 * np.maximum(1.0, np.abs(ui))
            new = ui + np.clip(step, -jump, jump)
            bad = ~done & (~np.isfinite(new) | (new <= lo_i) | (new >= hi_i))
            new = np.where(bad & both, 0.5 * (lo_i + hi_i), new)
            new = np.where(bad & ~both & np.isinf(hi_i), ui + jump, new)
            new = np.where(bad & ~both & np.isinf(lo_i), ui - jump, new)
        lo[idx], hi[idx] = lo_i, hi_i
        u[idx] = np.where(done & ~np.isfinite(new), ui, new)
        active[idx[done]] = False
    if np.any(active):  # pragma: no cover - never observed
        raise RuntimeError("scenario_epsilon: root finding did not converge")
    return u


def _log_target(beta):
    """log beta less a 1e-13 relative margin: the float64 log Q is accurate to ~6e-15
    relative (checked against mpmath), so computed log Q <= target implies Q <= beta."""
    lb = np.log(beta)
    return lb - _MARGIN * np.maximum(1.0, -lb)


def _bits(x):
    return np.asarray(x, dtype=np.float64).view(np.int64)


def _from_bits(b):
    return np.asarray(b, dtype=np.int64).view(np.float64)


def _smallest_true(pred, start):
    """Per element, the smallest float64 bit pattern b in [0, bits(1.0)] with pred(sel, b)
    True, for pred monotone in b (False at 0, True at 1.0); positive floats are ordered like
    their bits. Unit steps from ``start`` first (the usual case), then galloping + bisection.
    ``pred(sel, b)`` evaluates elements ``sel`` (index array) at bit patterns ``b``."""
    one = _bits(1.0)
    cur = np.clip(start, 0, one)
    allidx = np.arange(cur.size)
    down = pred(allidx, cur)                 # True: step down while the float below is True
    act = np.ones(cur.size, dtype=bool)
    for _ in range(4):
        idx = np.flatnonzero(act)
        if idx.size == 0:
            return cur
        cand = np.clip(cur[idx] + np.where(down[idx], -1, 1), 0, one)
        okc = pred(idx, cand)
        move = np.where(down[idx], okc, True)
        cur[idx] = np.where(move, cand, cur[idx])
        act[idx[np.where(down[idx], ~okc, okc)]] = False
    idx = np.flatnonzero(act)
    if idx.size == 0:
        return cur
    ok0 = pred(idx, cur[idx])
    lo = np.where(ok0, cur[idx] - 1, cur[idx])      # want pred(lo) False
    hi = np.where(ok0, cur[idx], cur[idx] + 1)      # want pred(hi) True
    step = np.ones(idx.size, dtype=np.int64)
    for _ in range(70):  # gallop outwards until the boundary is bracketed
        lo, hi = np.maximum(lo, 0), np.minimum(hi, one)
        bad_lo = (lo > 0) & pred(idx, lo)
        bad_hi = (hi < one) & ~pred(idx, hi)
        if not (np.any(bad_lo) or np.any(bad_hi)):
            break
        hi, lo = np.where(bad_lo, lo, hi), np.where(bad_hi, hi, lo)
        step = np.where(bad_lo | bad_hi, 2 * step, step)
        lo, hi = np.where(bad_lo, lo - step, lo), np.where(bad_hi, hi + step, hi)
    while np.any(hi - lo > 1):
        sub = np.flatnonzero(hi - lo > 1)
        mid = lo[sub] + (hi[sub] - lo[sub]) // 2
        ok = pred(idx[sub], mid)
        hi[sub], lo[sub] = np.where(ok, mid, hi[sub]), np.where(ok, lo[sub], mid)
    cur[idx] = hi
    return cur


def _tail_root(k, n, beta, want="eps"):
    """eps (conservative float64 e) or w = 1 - eps (conservative, i.e. rounded down)."""
    k, n, beta = np.broadcast_arrays(k, n, beta)
    shape = k.shape
    k, n, beta = k.ravel().astype(float), n.ravel().astype(float), beta.ravel().astype(float)
    out = np.ones(k.shape) if want == "eps" else np.zeros(k.shape)
    m = np.flatnonzero(k < n)
    if m.size == 0:
        return out.reshape(shape)
    km, nm, lt = k[m], n[m], _log_target(beta[m])
    u = _solve_logit(km, nm, lt)

    def e_ok(sel, b):  # Q(e) <= target at e = float(b)
        return _log_q_at_e(km[sel], nm[sel], _from_bits(b)) <= lt[sel]

    em = _from_bits(_smallest_true(e_ok, _bits(sc.expit(u))))
    if want == "eps":
        out[m] = em
        return out.reshape(shape)
    wm = 1.0 - em                      # exact for em >= 0.5; else round down so 1 - wm >= em
    wm = np.where(1.0 - wm < em, np.nextafter(wm, -1.0), wm)
    tiny = np.flatnonzero(sc.expit(-u) < _W_SMALL)
    if tiny.size:  # w itself carries the precision: search on w's bits

        def w_bad(sel, b):  # Q(1 - w) > target at w = float(b): True for large w
            t, wb = tiny[sel], _from_bits(b)
            with np.errstate(divide="ignore"):
                return _log_q(km[t], nm[t], 1.0 - wb, wb, np.log(wb)) > lt[t]

        wm[tiny] = _from_bits(_smallest_true(w_bad, _bits(sc.expit(-u[tiny]))) - 1)
    out[m] = wm
    return out.reshape(shape)


# -------------------------------------------------------------------------- scenario (Thm 1)
def scenario_epsilon(k: ArrayLike, n: ArrayLike, beta: ArrayLike) -> float | np.ndarray:
    """Tightest eps of Theorem 1: P(Bin(n, eps) <= k) = beta; 1.0 where k == n.

    k, n: counts (broadcast; ints or integral floats), beta in [1e-300, 1).
    Returns float (scalars) or float64 array: smallest float64 eps with computed tail <= beta.
    """
    kf, nf = _pair(k, n)
    b = _beta(beta)
    return _out(_tail_root(kf, nf, b, "eps"), k, n, beta)


def max_violations(n: ArrayLike, epsilon: ArrayLike, beta: ArrayLike) -> int | np.ndarray:
    """Largest k with scenario_epsilon(k, n, beta) <= epsilon; -1 if even k = 0 fails."""
    nf = _counts("n", n)
    eps = _prob("epsilon", epsilon)
    b = _beta(beta)
    nf, eps, b = (x.astype(float) for x in np.broadcast_arrays(nf, eps, b))
    lo = np.full(nf.shape, -1.0)          # eps(lo) <= epsilon  (eps(-1) := 0)
    hi = nf.copy()                          # eps(hi) > epsilon   (eps(n) = 1)
    while np.any(hi - lo > 1):
        act = hi - lo > 1
        mid = np.floor((lo + hi) / 2)
        val = np.ones(nf.shape)
        val[act] = _tail_root(mid[act], nf[act], b[act], "eps")
        ok = act & (val <= eps)
        lo = np.where(ok, mid, lo)
        hi = np.where(act & ~ok, mid, hi)
    res = lo.astype(np.int64)
    return _out(res, n, epsilon, beta)


def min_samples(epsilon: ArrayLike, beta: ArrayLike, k: ArrayLike = 0) -> int | np.ndarray:
    """Smallest n with scenario_epsilon(k, n, beta) <= epsilon (ValueError beyond 2**53)."""
    eps = _prob("epsilon", epsilon)
    b = _beta(beta)
    kf = _counts("k", k)
    eps, b, kf = (x.astype(float) for x in np.broadcast_arrays(eps, b, kf))
    lo = kf.copy()                                  # eps(k, k) = 1 > epsilon
    hi = np.maximum(kf + 1, np.ceil(kf / eps))      # n*eps <= k never suffices
    for _ in range(80):                             # double until eps(k, hi) <= epsilon
        bad = _tail_root(kf, hi, b, "eps") > eps
        if not np.any(bad):
            break
        lo = np.where(bad, hi, lo)
        hi = np.where(bad, hi * 2, hi)
        if np.any(hi > _MAX_COUNT):
            raise ValueError(f"min_samples: n exceeds 2**53 for epsilon={epsilon!r}, "
                             f"beta={beta!r}, k={k!r}")
    while np.any(hi - lo > 1):
        act = hi - lo > 1
        mid = np.floor((lo + hi) / 2)
        val = np.zeros(hi.shape)
        val[act] = _tail_root(kf[act], mid[act], b[act], "eps")
        ok = act & (val <= eps)
        hi = np.where(ok, mid, hi)
        lo = np.where(act & ~ok, mid, lo)
    return _out(hi.astype(np.int64), epsilon, beta, k)


def iterative_sample_size(epsilon: ArrayLike, beta: ArrayLike) -> int | np.ndarray:
    """ICRA 2023 per-round N: the smallest N with ``(1 - eps)^N <= beta``, i.e.
    ``ceil(ln beta / ln(1 - eps))`` (docs/method.md §5): a clean round of N i.i.d. samples then
    bounds the violation rate by ``eps`` at confidence ``1 - beta``. It equals
    ``min_samples(eps, beta, k=0)``; 36,823 at (1e-3, 1e-16), 3,684,118 at (1e-5, 1e-16).

    Evaluated in decimal arithmetic 60 digits beyond N's own, with ``-ln(1 - eps)`` from its series for small
    ``eps`` (so a subnormal ``eps`` such as 1e-320 is exact, not lost in ``1 - eps``), and an
    exact rational check where ``ln beta / ln(1 - eps)`` lies next to an integer (eps 0.5,
    beta 0.25: N = 2). Scalar inputs give a Python int of any size (about 3.7e321 at
    eps = 1e-320); array inputs an int64 array, or a ValueError where an N exceeds int64.
    """
    eps = _prob("epsilon", epsilon)
    b = _prob("beta", beta)
    eps, b = np.broadcast_arrays(eps, b)
    sizes = [_iterative_size(float(eps[idx]), float(b[idx])) for idx in np.ndindex(eps.shape)]
    if all(np.ndim(x) == 0 for x in (epsilon, beta)):
        return sizes[0]
    if max(sizes, default=0) > np.iinfo(np.int64).max:
        raise ValueError(f"iterative_sample_size: N exceeds int64 for some epsilon in {epsilon!r}; "
                         "pass scalars to get it as a Python int")
    return np.asarray(sizes, dtype=np.int64).reshape(eps.shape)


def _iterative_size(eps: float, beta: float) -> int:
    """Smallest integer N with ``(1 - eps)^N <= beta`` for float64 ``eps, beta`` in (0, 1)."""
    with localcontext() as ctx:  # 60 digits beyond the integer part of N (up to ~330 digits)
        ctx.prec = 64 + max(0, math.ceil(-math.log10(eps)))
        e, bb = Decimal(eps), Decimal(beta)
        if e < Decimal("1e-12"):  # -ln(1 - e) = e + e^2/2 + e^3/3 + ...: truncation below e^4
            minus_log = e + e * e / 2 + e * e * e / 3
        else:
            minus_log = -(Decimal(1) - e).ln()
        x = -bb.ln() / minus_log
        n = int(x.to_integral_value(rounding="ROUND_CEILING"))
        nearest = int(x.to_integral_value(rounding="ROUND_HALF_EVEN"))
        if nearest >= 1 and abs(x - nearest) <= Decimal("1e-40") * x and nearest <= 100_000:
            n = nearest if (1 - Fraction(eps)) ** nearest <= Fraction(beta) else nearest + 1
    return max(n, 1)


# ------------------------------------------------------------------------- conformal (Thm 2)
def safe_fraction_params(k: ArrayLike, n: ArrayLike) -> tuple[float | np.ndarray, float | np.ndarray]:
    """(a, b) = (n - k, k + 1) of the Beta law of the safe fraction (float64 arrays/floats)."""
    kf, nf = _pair(k, n)
    return _out(nf - kf, k, n), _out(kf + 1, k, n)


def safe_fraction_mean(k: ArrayLike, n: ArrayLike) -> float | np.ndarray:
    """Mean safe fraction (n - k) / (n + 1)."""
    kf, nf = _pair(k, n)
    return _out((nf - kf) / (nf + 1), k, n)


def _law(k, n):
    kf, nf = _pair(k, n)
    if np.any(kf >= nf):
        raise ValueError("k must be < n for the safe-fraction law Beta(n-k, k+1); got k == n")
    return kf, nf


def _unit(name, x):
    x = np.asarray(x, dtype=np.float64)
    if not np.all((x >= 0) & (x <= 1)):
        raise ValueError(f"{name} must lie in [0, 1]; got {name}={x!r}")
    return x


def safe_fraction_pdf(x: ArrayLike, k: ArrayLike, n: ArrayLike) -> float | np.ndarray:
    """Density of Beta(n - k, k + 1) at x in [0, 1] (k < n)."""
    from scipy import stats  # about 1 s to import: kept out of ``python -m reachjax certify``

    kf, nf = _law(k, n)
    return _out(stats.beta.pdf(_unit("x", x), nf - kf, kf + 1), x, k, n)


def safe_fraction_cdf(x: ArrayLike, k: ArrayLike, n: ArrayLike) -> float | np.ndarray:
    """P(safe fraction <= x) = I_x(n-k, k+1) = P(Bin(n, 1-x) <= k), by the same accurate
    tail evaluation as the certificates (x near 1: 1 - x is exact)."""
    kf, nf = _law(k, n)
    kb, nb, xb = np.broadcast_arrays(kf, nf, _unit("x", x))
    kr, nr, xr = kb.ravel(), nb.ravel(), xb.ravel()
    with np.errstate(divide="ignore"):
        q = np.exp(_log_q(kr, nr, 1.0 - xr, xr, np.log(xr)))
    return _out(q.reshape(xb.shape), x, k, n)


def safe_fraction_quantile(q: ArrayLike, k: ArrayLike, n: ArrayLike) -> float | np.ndarray:
    """q-quantile of Beta(n - k, k + 1) for q in [1e-300, 1), rounded down (conservative).

    Root of P(Bin(n, 1 - w) <= k) = q, never forming 1 - q; quantiles below 1e-4 are
    searched on w itself and keep full relative precision.
    """
    kf, nf = _law(k, n)
    qq = _prob("q", q, BETA_MIN, lo_closed=True)
    return _out(_tail_root(kf, nf, qq, "w"), q, k, n)


def conformal_epsilon(k: ArrayLike, n: ArrayLike, beta: ArrayLike) -> float | np.ndarray:
    """1 - (beta-quantile of the safe fraction Beta(n-k, k+1)), without cancellation: the
    (1 - beta)-quantile of the unsafe fraction Beta(k+1, n-k) via its upper tail. That tail
    I_{1-e}(n-k, k+1) is the binomial tail of Theorem 1, so this shares scenario_epsilon's
    evaluation (Lemma 1 holds to the last bit; tests check it against mpmath's Beta integral).
    """
    kf, nf = _pair(k, n)
    b = _beta(beta)
    return _out(_tail_root(kf, nf, b, "eps"), k, n, beta)


def conformal_discard_count(n: ArrayLike, alpha: ArrayLike) -> int | np.ndarray:
    """k = n - ceil((n + 1)(1 - alpha)): split conformal at level alpha == discarding k.

    The conformal threshold (ceil((n+1)(1-alpha))-th smallest score) is the largest score
    left after discarding the k largest. Exact rational arithmetic on the float64 alpha;
    returns -1 where alpha < 1/(n+1) (infinite conformal threshold).
    """
    nf = _counts("n", n)
    a = _prob("alpha", alpha)
    nf, a = np.broadcast_arrays(nf, a)
    out = np.empty(nf.shape, dtype=np.int64)
    for idx in np.ndindex(nf.shape):
        ni = int(nf[idx])
        m = math.ceil((ni + 1) * (1 - Fraction(float(a[idx]))))
        out[idx] = ni - m if m <= ni else -1
    return _out(out, n, alpha)


def clopper_pearson_interval(x: ArrayLike, n: ArrayLike, confidence: float = 0.95
                             ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Exact two-sided (low, high) for a binomial fraction with x successes out of n."""
    xf, nf = _pair(x, n)
    if np.any(nf < 1):
        raise ValueError("n must be >= 1 for a confidence interval")
    c = _prob("confidence", confidence)
    half = np.broadcast_to((1.0 - c) / 2.0, xf.shape)  # 1 - c is exact for c >= 0.5
    high = _tail_root(xf, nf, half, "eps")
    low = _tail_root(nf - xf, nf, half, "w")
    return _out(low, x, n, confidence), _out(high, x, n, confidence)


def wilson_interval(x: ArrayLike, n: ArrayLike, confidence: float = 0.95
                    ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Two-sided Wilson score interval ``(low, high)`` for a binomial fraction ``x / n``.

    The roots in ``p`` of ``(x/n - p)^2 = z^2 p (1 - p) / n``, ``z`` the normal
    ``(1 + confidence) / 2`` quantile. Written without cancellation: with
    ``A = x + z^2/2`` and ``B = z sqrt(x (n - x) / n + z^2/4)``, ``low = x^2 / (n (A + B))``
    (exactly 0 at ``x = 0``) and ``high = 1 - low(n - x)``.
    """
    xf, nf = _pair(x, n)
    if np.any(nf < 1):
        raise ValueError("n must be >= 1 for a confidence interval")
    c = float(_prob("confidence", confidence))
    z = float(-sc.ndtri((1.0 - c) / 2.0))

    def lower(s):
        a = s + z * z / 2
        b = z * np.sqrt(s * (nf - s) / nf + z * z / 4)
        return s * s / (nf * (a + b))

    low, high = lower(xf), 1.0 - lower(nf - xf)
    return _out(low, x, n), _out(high, x, n)


PAIRED_INTERVALS = ("tango", "newcombe")


def paired_difference_interval(n11: ArrayLike, n10: ArrayLike, n01: ArrayLike, n00: ArrayLike,
                               confidence: float = 0.95, *, method: str = "tango"
                               ) -> tuple[float | np.ndarray, float | np.ndarray]:
    """Score interval ``(low, high)`` for the difference of two paired proportions.

    ``n`` items are classified twice; ``n10`` are "yes" in the first classification and
    "no" in the second, ``n01`` the reverse, ``n11`` / ``n00`` agree. The difference is
    ``theta = p1 - p2 = (n10 - n01) / n`` with ``p1 = (n11 + n10) / n``, ``p2 = (n11 + n01) / n``.

    ``method="tango"`` (default): Tango's (1998, Stat. Med. 17:891) asymptotic score interval,
    the ``theta`` with ``|T(theta)| <= z`` for

        T(theta) = (n10 - n01 - n theta) / sqrt(n (2 q(theta) + theta (1 - theta))),

    ``q(theta)`` the maximum-likelihood ``P(01)`` under the constraint
    ``P(10) - P(01) = theta`` (the non-negative root of ``2 n q^2 + B q + C = 0``,
    ``B = -n10 - n01 + (2 n - n10 + n01) theta``, ``C = -n01 theta (1 - theta)``; for
    ``theta < 0`` by the symmetry ``T(theta; n10, n01) = -T(-theta; n01, n10)``). The bounds
    are bracketed by bisection to ``2**-60`` and the outer end of each bracket is returned.
    With no discordant item the interval is ``+- z^2 / (n + z^2)``.

    ``method="newcombe"``: Newcombe's hybrid score interval (method 10 of Newcombe 1998,
    Stat. Med. 17:2635): with ``(l_i, u_i)`` the Wilson intervals of ``p_i``,
    ``low = theta - sqrt((p1 - l1)^2 - 2 phi (p1 - l1)(u2 - p2) + (u2 - p2)^2)`` and
    ``high = theta + sqrt((u1 - p1)^2 - 2 phi (u1 - p1)(p2 - l2) + (p2 - l2)^2)``, where
    ``phi = (n11 n00 - n10 n01 - n/2) / sqrt(e f g h)`` when ``n11 n00 - n10 n01 > n/2`` (the
    correction Newcombe gives for his method 11), ``(n11 n00 - n10 n01) / sqrt(e f g h)`` when
    negative, else 0 (``e, f, g, h`` the margins; ``phi = 0`` when one is 0). Without the
    correction ``phi = 1`` when ``n10 = n01 = 0`` and the width is 0 at ``p1 = 1/2``.

    Both are approximate. Exact coverage at ``n = 200`` and Monte Carlo at ``2,000``
    (``benchmarks/interval_coverage.py``) put Tango's closer to the nominal level on nested
    sets with few discordant items, where Newcombe's behaves like the Wald interval.
    Counts broadcast (ints or integral floats, ``n >= 1``); float64 throughout.
    """
    c11, c10, c01, c00 = (_counts(name, v) for name, v in
                          (("n11", n11), ("n10", n10), ("n01", n01), ("n00", n00)))
    c11, c10, c01, c00 = np.broadcast_arrays(c11, c10, c01, c00)
    n = c11 + c10 + c01 + c00
    if np.any(n < 1):
        raise ValueError("paired_difference_interval needs n = n11 + n10 + n01 + n00 >= 1")
    if method not in PAIRED_INTERVALS:
        raise ValueError(f"method must be one of {PAIRED_INTERVALS}; got method={method!r}")
    c = float(_prob("confidence", confidence))
    inputs = (n11, n10, n01, n00)
    if method == "tango":
        low, high = _tango(c10, c01, n, float(-sc.ndtri((1.0 - c) / 2.0)))
        return _out(low, *inputs), _out(high, *inputs)
    x1, x2 = c11 + c10, c11 + c01
    l1, u1 = (np.asarray(b, np.float64) for b in wilson_interval(x1, n, c))
    l2, u2 = (np.asarray(b, np.float64) for b in wilson_interval(x2, n, c))
    p1, p2 = x1 / n, x2 / n
    theta = (c10 - c01) / n
    margins = (c11 + c10) * (c01 + c00) * (c11 + c01) * (c10 + c00)
    cross = c11 * c00 - c10 * c01
    adjusted = np.where(cross > n / 2, cross - n / 2, np.where(cross < 0, cross, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(margins > 0, adjusted / np.sqrt(margins), 0.0)
    phi = np.clip(phi, -1.0, 1.0)
    dl1, du1, dl2, du2 = p1 - l1, u1 - p1, p2 - l2, u2 - p2
    below = np.sqrt(np.maximum(dl1 * dl1 - 2 * phi * dl1 * du2 + du2 * du2, 0.0))
    above = np.sqrt(np.maximum(du1 * du1 - 2 * phi * du1 * dl2 + dl2 * dl2, 0.0))
    low, high = np.maximum(theta - below, -1.0), np.minimum(theta + above, 1.0)
    return _out(low, *inputs), _out(high, *inputs)


def _tango_statistic(b, c, n, theta):
    """Tango's score statistic ``T(theta)`` (``b = n10``, ``c = n01``); for ``theta < 0`` through
    ``T(theta; b, c) = -T(-theta; c, b)``, so the constrained root is always the non-negative one."""
    neg = theta < 0
    b, c, t = np.where(neg, c, b), np.where(neg, b, c), np.abs(theta)
    big_b = -b - c + (2 * n - b + c) * t
    big_c = -c * t * (1 - t)                                  # <= 0: one non-negative root
    q = (-big_b + np.sqrt(np.maximum(big_b * big_b - 8 * n * big_c, 0.0))) / (4 * n)
    with np.errstate(divide="ignore", invalid="ignore"):
        stat = (b - c - n * t) / np.sqrt(n * (2 * q + t * (1 - t)))
    return np.where(neg, -stat, stat)


def _tango(b, c, n, z):
    """``(low, high)`` of Tango's score interval by bisection on either side of the estimate
    (``T`` falls with ``theta``). Each end is the outer end of its final bracket (where
    ``|T| > z``, or +-1), so the returned interval contains the exact one."""
    est = (b - c) / n
    lo_u, hi_u = est.copy(), np.ones(est.shape)       # upper end: T(lo_u) >= -z > T(hi_u)
    lo_l, hi_l = -np.ones(est.shape), est.copy()      # lower end: T(lo_l) > z >= T(hi_l)
    for _ in range(62):
        mid = 0.5 * (lo_u + hi_u)
        with np.errstate(invalid="ignore"):
            out = _tango_statistic(b, c, n, mid) < -z
        hi_u, lo_u = np.where(out, mid, hi_u), np.where(out, lo_u, mid)
        mid = 0.5 * (lo_l + hi_l)
        with np.errstate(invalid="ignore"):
            out = _tango_statistic(b, c, n, mid) > z
        lo_l, hi_l = np.where(out, mid, lo_l), np.where(out, hi_l, mid)
    return lo_l, hi_u


def certificate_summary(n: int, k: int, beta: float) -> dict:
    """JSON-ready dict for ``python -m reachjax certify --n N --k K --beta B``."""
    eps = scenario_epsilon(k, n, beta)
    if np.ndim(eps):
        raise ValueError("certificate_summary takes scalar n, k, beta")
    n_i, k_i = int(_counts("n", n)), int(_counts("k", k))
    a, b = safe_fraction_params(k_i, n_i)
    return {
        "n": n_i, "k": k_i, "beta": float(beta), "epsilon": float(eps),
        "safety": float(1.0 - eps), "conformal_alpha": int(a), "conformal_beta": int(b),
        "conformal_mean": float(safe_fraction_mean(k_i, n_i)),
        "method": "robust scenario (Theorem 1) = conformal Beta(n-k, k+1) beta-quantile (Lemma 1)",
    }
