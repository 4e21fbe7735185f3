"""Block-tridiagonal SPD solves with 3x3 blocks: parallel cyclic reduction (ceil(log2 N) levels
of batched 3x3 Cholesky solves) or a block Thomas scan, reverse-differentiable through a custom
VJP whose adjoint is another solve with the same matrix."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

BLOCK = 3  # dofs per body (slide x, slide z, hinge y in the strand)
METHODS = ("pcr", "scan")
AUTO = "auto"


def resolve_method(method: str = AUTO) -> str:
    """The solve `method` names: "pcr", "scan", or "auto" = "scan" on a CPU backend and "pcr" on
    an accelerator (the default backend at trace time). On a CPU the scan's O(N) work beats PCR's
    O(N log N) and its program is smaller (PCR unrolls its levels): on a 2-core CPU the semicircle's
    10-move print (N = 46) compiles in 7.0 s instead of 9.0 s and runs in 1.06 s instead of 1.42 s
    (`benchmarks.cpu_codegen`); on a GPU the scan's N sequential steps are N kernel launches where
    PCR needs ceil(log2 N) levels."""
    if method == AUTO:
        return "scan" if jax.default_backend() == "cpu" else "pcr"
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS + (AUTO,)}, got {method!r}")
    return method


def _chol(a):
    """Cholesky factor L (lower) of SPD blocks a (..., b, b), unrolled for a small static b."""
    b = a.shape[-1]
    cols = [[None] * b for _ in range(b)]
    for j in range(b):
        s = a[..., j, j] - sum(cols[j][k] ** 2 for k in range(j))
        cols[j][j] = jnp.sqrt(s)
        for i in range(j + 1, b):
            cols[i][j] = (a[..., i, j] - sum(cols[i][k] * cols[j][k] for k in range(j))) / cols[j][j]
    return cols


def _chol_solve(lfac, rhs):
    """Solve L L^T x = rhs for rhs (..., b, k), with L from `_chol` (nested lists of (...) arrays)."""
    b = len(lfac)
    y = [None] * b
    for i in range(b):
        y[i] = (rhs[..., i, :] - sum(lfac[i][k][..., None] * y[k] for k in range(i))) / lfac[i][i][..., None]
    x = [None] * b
    for i in reversed(range(b)):
        x[i] = (y[i] - sum(lfac[k][i][..., None] * x[k] for k in range(i + 1, b))) / lfac[i][i][..., None]
    return jnp.stack(x, axis=-2)


def _spd_solve(a, rhs):
    return _chol_solve(_chol(a), rhs)


def _sym(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _shift(x, s, fill):
    """x[i - s] for s > 0 (x[i + |s|] for s < 0) along axis 0, `fill` (one block) outside."""
    n = x.shape[0]
    pad = jnp.broadcast_to(fill, (min(abs(s), n),) + x.shape[1:]).astype(x.dtype)
    if s > 0:
        return jnp.concatenate([pad, x[: n - s]], 0) if s < n else pad
    s = -s
    return jnp.concatenate([x[s:], pad], 0) if s < n else pad


def _pcr(diag, upper, rhs):
    """Parallel cyclic reduction: level s eliminates the couplings to i -+ s from every row at once.

    diag (N, b, b) D_i, up (N, b, b) U_i = H[i, i + s] (0 past the end), lo L_i = H[i, i - s]."""
    n, b = diag.shape[0], diag.shape[1]
    eye = jnp.eye(b, dtype=diag.dtype)
    zero = jnp.zeros((b, b), diag.dtype)
    zr = jnp.zeros(rhs.shape[1:], rhs.dtype)
    up = jnp.concatenate([upper, zero[None]], 0)
    lo = _shift(jnp.swapaxes(up, -1, -2), 1, zero)
    d, r = diag, rhs
    s = 1
    while s < n:
        d_m, lo_m, up_m, r_m = _shift(d, s, eye), _shift(lo, s, zero), _shift(up, s, zero), _shift(r, s, zr)
        d_p, lo_p, up_p, r_p = _shift(d, -s, eye), _shift(lo, -s, zero), _shift(up, -s, zero), _shift(r, -s, zr)
        ym = _spd_solve(d_m, jnp.concatenate([up_m, lo_m, r_m], -1))  # D_{i-s}^-1 [U, L, r]_{i-s}
        yp = _spd_solve(d_p, jnp.concatenate([lo_p, up_p, r_p], -1))  # D_{i+s}^-1 [L, U, r]_{i+s}
        am = -lo @ ym  # alpha_i [U, L, r]_{i-s} with alpha_i = -L_i D_{i-s}^-1
        ap = -up @ yp
        d = _sym(d + am[..., :b] + ap[..., :b])
        lo = am[..., b : 2 * b]
        up = ap[..., b : 2 * b]
        r = r + am[..., 2 * b :] + ap[..., 2 * b :]
        s *= 2
    return _spd_solve(d, r)


def _block_thomas(diag, upper, rhs):
    """Block LDL^T (Thomas) with a sequential `lax.scan` over the N blocks (O(N) work, N steps)."""
    b = diag.shape[-1]
    zero = jnp.zeros((b, b), diag.dtype)
    lo = jnp.concatenate([zero[None], jnp.swapaxes(upper, -1, -2)], 0)  # L_i = U_{i-1}^T
    up = jnp.concatenate([upper, zero[None]], 0)

    def fwd(carry, x):
        s_prev, y_prev = carry  # S_{i-1}^-1 U_{i-1} and S_{i-1}^-1 y_{i-1}
        d_i, lo_i, up_i, r_i = x
        s_i = _sym(d_i - lo_i @ s_prev)
        y_i = r_i - lo_i @ y_prev
        lf = _chol(s_i)
        z = _chol_solve(lf, jnp.concatenate([up_i, y_i], -1))
        return (z[:, :b], z[:, b:]), (z[:, :b], z[:, b:])

    init = (zero, jnp.zeros(rhs.shape[1:], rhs.dtype))
    _, (g, w) = jax.lax.scan(fwd, init, (diag, lo, up, rhs))  # g_i = S_i^-1 U_i, w_i = S_i^-1 y_i

    def bwd(x_next, gw):
        g_i, w_i = gw
        x_i = w_i - g_i @ x_next
        return x_i, x_i

    _, x = jax.lax.scan(bwd, jnp.zeros(rhs.shape[1:], rhs.dtype), (g, w), reverse=True)
    return x


def tridiag_solve(diag, upper, rhs, method: str = AUTO):
    """Solve the symmetric positive definite block-tridiagonal system H x = rhs.

    diag: (N, b, b) diagonal blocks H[i, i]; upper: (N - 1, b, b) blocks H[i, i + 1] (H[i + 1, i]
    is its transpose); rhs: (N, b) or (N, b, k). Returns x with rhs's shape. `method`: "pcr"
    (parallel cyclic reduction, ceil(log2 N) levels of batched b x b solves: few kernels on a GPU),
    "scan" (block Thomas, a sequential scan over N) or "auto" (`resolve_method`). Both are plain
    jnp ops (jit, vmap); the reverse-mode derivative is the adjoint solve (custom VJP; diag blocks
    must be symmetric, as H is; forward-mode jvp is not defined).
    """
    diag, upper, rhs = jnp.asarray(diag), jnp.asarray(upper), jnp.asarray(rhs)
    if diag.ndim != 3 or diag.shape[1] != diag.shape[2] or diag.shape[0] < 1:
        raise ValueError(f"diag must have shape (N, b, b) with N >= 1, got {diag.shape}")
    n, b = diag.shape[0], diag.shape[1]
    if upper.shape != (n - 1, b, b):
        raise ValueError(f"upper must have shape (N - 1, b, b) = {(n - 1, b, b)}, got {upper.shape}")
    if rhs.ndim not in (2, 3) or rhs.shape[:2] != (n, b):
        raise ValueError(f"rhs must have shape (N, b) or (N, b, k) with (N, b) = {(n, b)}, got {rhs.shape}")
    method = resolve_method(method)
    vec = rhs.ndim == 2
    r = rhs[..., None] if vec else rhs
    dtype = jnp.result_type(diag, upper, r)
    x = _solve(method, diag.astype(dtype), upper.astype(dtype), r.astype(dtype))
    return x[..., 0] if vec else x


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _solve(method, diag, upper, r):
    """x = H^-1 r, with the adjoint of a symmetric solve (one more solve, no autodiff through the
    elimination: smaller reverse-mode programs, faster to compile and to run)."""
    return _pcr(diag, upper, r) if method == "pcr" else _block_thomas(diag, upper, r)


def _solve_fwd(method, diag, upper, r):
    x = _solve(method, diag, upper, r)
    return x, (diag, upper, x)


def _solve_bwd(method, res, x_bar):
    diag, upper, x = res
    r_bar = _solve(method, diag, upper, x_bar)  # H is symmetric: H^-T = H^-1
    d_bar = -_sym(jnp.einsum("nik,njk->nij", r_bar, x))
    u_bar = -(jnp.einsum("nik,njk->nij", r_bar[:-1], x[1:]) + jnp.einsum("nik,njk->nij", x[:-1], r_bar[1:]))
    return d_bar, u_bar, r_bar


_solve.defvjp(_solve_fwd, _solve_bwd)
