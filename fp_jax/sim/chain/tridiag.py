"""Block-tridiagonal SPD solves with 3x3 blocks, reverse-differentiable through a custom VJP whose
adjoint is another solve with the same matrix: parallel cyclic reduction (ceil(log2 N) levels of
batched 3x3 Cholesky solves; an accelerator's default) or, for a CPU, odd-even reduction down to
a few blocks and then a block Thomas scan from both ends ("scan")."""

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
    O(N log N) and its program is smaller (PCR unrolls all its levels): one solve of N = 46 takes
    7 us against PCR's 45 us on a 2-core CPU. On a GPU every sequential step is a kernel launch,
    where PCR needs ceil(log2 N) levels."""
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


def _mm(a, b):
    """a @ b over the last two axes of small blocks as a broadcast multiply and a sum: XLA's CPU
    backend fuses it with its neighbours, where a dot of 3x3 blocks is a call of its own."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _pad_to_odd(diag, upper, rhs):
    """An even-sized system with a decoupled identity block (zero coupling, zero right-hand side)
    appended: an odd block count, the same solution in the first N blocks."""
    if diag.shape[0] % 2:
        return diag, upper, rhs
    b, k = diag.shape[-1], rhs.shape[-1]
    return (jnp.concatenate([diag, jnp.eye(b, dtype=diag.dtype)[None]], 0),
            jnp.concatenate([upper, jnp.zeros((1, b, b), upper.dtype)], 0),
            jnp.concatenate([rhs, jnp.zeros((1, b, k), rhs.dtype)], 0))


SCAN_UNROLL = 1
"""Steps of the block Thomas sweeps per loop iteration (`lax.scan` unroll). Measured on a 2-core
CPU, the semicircle's 10-move print (N = 46, two halvings, then 12 blocks): unroll 2 runs it in
0.664 s against 0.679 s and compiles in the same 7.5 s; without the halvings (46 blocks), 0.699
against 0.736 s for 1.2 s more compile."""


def _block_thomas(diag, upper, rhs):
    """Block LDL^T (Thomas) from both ends at once (a twisted factorisation): one `lax.scan` of
    ceil(N / 2) steps whose two lanes eliminate blocks 0, 1, ... and N - 1, N - 2, ... towards the
    middle block, which couples both, then back-substitute outwards. O(N) work in half the
    sequential steps of a one-way sweep (each step a fixed count of small kernels on a CPU)."""
    n, b, k = diag.shape[0], diag.shape[-1], rhs.shape[-1]
    if n == 1:
        return _spd_solve(diag, rhs)
    diag, upper, rhs = _pad_to_odd(diag, upper, rhs)  # the lanes meet at one middle block
    h = diag.shape[0] // 2  # the middle block; each lane holds h blocks
    zero = jnp.zeros((1, b, b), diag.dtype)
    up_t = jnp.swapaxes(upper, -1, -2)  # H[i + 1, i]
    # lane 0: blocks 0 .. h-1 (coupling to the block before: H[i, i-1], after: H[i, i+1]);
    # lane 1: blocks N-1 .. h+1 (before in the lane is i + 1: H[i, i+1], after is i - 1: H[i, i-1])
    lane = lambda a, c: jnp.stack([a, c], 1)
    xs = (lane(diag[:h], diag[::-1][:h]),
          lane(jnp.concatenate([zero, up_t[: h - 1]], 0), jnp.concatenate([zero, upper[::-1][: h - 1]], 0)),
          lane(upper[:h], up_t[::-1][:h]),
          lane(rhs[:h], rhs[::-1][:h]))

    def fwd(carry, x):
        g_prev, w_prev = carry  # S_{i-1}^-1 (coupling to i) and S_{i-1}^-1 y_{i-1}, per lane
        d_i, lo_i, up_i, r_i = x
        s_i = _sym(d_i - _mm(lo_i, g_prev))
        z = _chol_solve(_chol(s_i), jnp.concatenate([up_i, r_i - _mm(lo_i, w_prev)], -1))
        out = (z[..., :b], z[..., b:])
        return out, out

    init = (jnp.zeros((2, b, b), diag.dtype), jnp.zeros((2, b, k), rhs.dtype))
    (g_h, w_h), (g, w) = jax.lax.scan(fwd, init, xs, unroll=SCAN_UNROLL)
    s_mid = _sym(diag[h] - _mm(up_t[h - 1], g_h[0]) - _mm(upper[h], g_h[1]))
    x_mid = _spd_solve(s_mid, rhs[h] - _mm(up_t[h - 1], w_h[0]) - _mm(upper[h], w_h[1]))

    def bwd(x_next, gw):
        g_i, w_i = gw
        x_i = w_i - _mm(g_i, x_next)
        return x_i, x_i

    _, x = jax.lax.scan(bwd, jnp.stack([x_mid, x_mid]), (g, w), reverse=True, unroll=SCAN_UNROLL)
    return jnp.concatenate([x[:, 0], x_mid[None], x[::-1, 1]], 0)[:n]


THOMAS_BLOCKS = 12
"""`_reduce_solve` halves a system by odd-even reduction while it has more blocks than this, then
runs the Thomas scan. Measured on a 2-core CPU, N = 46, per solve: 15 us (Thomas alone), 11 us
(one halving), 7 us (two: 12 blocks left), 6.3 us (three). Each halving adds to the program: the
semicircle's 10-move print compiles in 6.1 s (no halving), 6.8 s (one), 7.5 s (two) and runs in
0.736, 0.710, 0.679 s."""


def _reduce_solve(diag, upper, rhs):
    """Block odd-even (cyclic) reduction: eliminate the odd blocks (one batched 3x3 solve for all
    of them: the Schur complement of an SPD matrix is SPD), solve the half-size system of the
    even blocks the same way, and back-substitute the odd ones. O(N) work; the levels run while
    the system has more than `THOMAS_BLOCKS` blocks, the rest is `_block_thomas`."""
    n, b, k = diag.shape[0], diag.shape[-1], rhs.shape[-1]
    if n <= THOMAS_BLOCKS:
        return _block_thomas(diag, upper, rhs)
    diag, upper, rhs = _pad_to_odd(diag, upper, rhs)  # the last block is even
    u_eo, u_oe = upper[0::2], upper[1::2]  # H[2j, 2j+1] and H[2j+1, 2j+2]
    u_eo_t, u_oe_t = jnp.swapaxes(u_eo, -1, -2), jnp.swapaxes(u_oe, -1, -2)
    z = _chol_solve(_chol(diag[1::2]), jnp.concatenate([u_eo_t, u_oe, rhs[1::2]], -1))
    a, c, y = z[..., :b], z[..., b : 2 * b], z[..., 2 * b :]  # D_o^-1 [H[o, o-1], H[o, o+1], r_o]
    zb, zr = jnp.zeros((1, b, b), diag.dtype), jnp.zeros((1, b, k), rhs.dtype)
    d2 = _sym(diag[0::2] - jnp.concatenate([_mm(u_eo, a), zb]) - jnp.concatenate([zb, _mm(u_oe_t, c)]))
    r2 = rhs[0::2] - jnp.concatenate([_mm(u_eo, y), zr]) - jnp.concatenate([zr, _mm(u_oe_t, y)])
    x_e = _reduce_solve(d2, -_mm(u_eo, c), r2)
    x_o = y - _mm(a, x_e[:-1]) - _mm(c, x_e[1:])
    x = jnp.concatenate([jnp.stack([x_e[:-1], x_o], 1).reshape(-1, b, k), x_e[-1:]], 0)
    return x[:n]


def tridiag_solve(diag, upper, rhs, method: str = AUTO):
    """Solve the symmetric positive definite block-tridiagonal system H x = rhs.

    diag: (N, b, b) diagonal blocks H[i, i]; upper: (N - 1, b, b) blocks H[i, i + 1] (H[i + 1, i]
    is its transpose); rhs: (N, b) or (N, b, k). Returns x with rhs's shape. `method`: "pcr"
    (parallel cyclic reduction, ceil(log2 N) levels of batched b x b solves: few kernels on a GPU),
    "scan" (odd-even reduction while more than `THOMAS_BLOCKS` blocks are left, then a two-lane
    block Thomas scan of ceil(N' / 2) steps) or "auto" (`resolve_method`). Both are plain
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
    return _pcr(diag, upper, r) if method == "pcr" else _reduce_solve(diag, upper, r)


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
