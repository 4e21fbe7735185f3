"""A linear-cost `mjx.step` for chains of 3-dof bodies (issue #2: cost per step at most linear in N).

For a model whose N bodies are each a child of the world with 3 dofs (dof k belongs to body k // 3)
and whose couplings (equality constraints, contacts, tendons) join a body only to the world, itself
or a neighbour, every matrix MJX factorises in a Newton step with `implicitfast` is
block-tridiagonal with 3x3 blocks:

* the Newton Hessian H = M + J^T diag(D * active) J (`solver._update_gradient`), and
* qm = M - dt * qDeriv (`forward.implicit`).

MJX (3.17) builds both densely (nefc nv^2) and factorises them densely (nv^3). `step` runs MJX's
own pipeline (`fwd_position`, sensors, `fwd_velocity`, `fwd_actuation`, `fwd_acceleration`,
`_linesearch`, `_update_constraint`, the warm start of `solver.solve`, `_advance`) and replaces
only those two dense factorisations by a block assembly straight from J reshaped (nefc, N, 3) and a
block-tridiagonal solve (parallel cyclic reduction: ceil(log2 N) levels of batched 3x3 Cholesky
solves, plain jnp ops, reverse-differentiable). With `iterations == 1` the final gradient update
of MJX's solver body (a full Hessian build and factorisation whose result is never read) is
skipped. Same physics, same float32 arithmetic up to rounding.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, forward, math, sensor, solver, support
from mujoco.mjx._src.types import (
    ConeType,
    DisableBit,
    EqType,
    IntegratorType,
    JointType,
    SolverType,
    TrnType,
    WrapType,
)

BLOCK = 3  # dofs per body (slide x, slide z, hinge y in the strand)
METHODS = ("pcr", "scan")


# ----------------------------------------------------------------------------------------------
# block-tridiagonal SPD solve
# ----------------------------------------------------------------------------------------------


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


def tridiag_solve(diag, upper, rhs, method: str = "pcr"):
    """Solve the symmetric positive definite block-tridiagonal system H x = rhs.

    diag: (N, b, b) diagonal blocks H[i, i]; upper: (N - 1, b, b) blocks H[i, i + 1] (H[i + 1, i]
    is its transpose); rhs: (N, b) or (N, b, k). Returns x with rhs's shape. `method`: "pcr"
    (parallel cyclic reduction, ceil(log2 N) levels of batched b x b solves: few kernels on a GPU)
    or "scan" (block Thomas, a sequential scan over N). Both are plain jnp ops (jit, vmap); the
    reverse-mode derivative is the adjoint solve (custom VJP; diag blocks must be symmetric, as H
    is; forward-mode jvp is not defined).
    """
    diag, upper, rhs = jnp.asarray(diag), jnp.asarray(upper), jnp.asarray(rhs)
    if diag.ndim != 3 or diag.shape[1] != diag.shape[2] or diag.shape[0] < 1:
        raise ValueError(f"diag must have shape (N, b, b) with N >= 1, got {diag.shape}")
    n, b = diag.shape[0], diag.shape[1]
    if upper.shape != (n - 1, b, b):
        raise ValueError(f"upper must have shape (N - 1, b, b) = {(n - 1, b, b)}, got {upper.shape}")
    if rhs.ndim not in (2, 3) or rhs.shape[:2] != (n, b):
        raise ValueError(f"rhs must have shape (N, b) or (N, b, k) with (N, b) = {(n, b)}, got {rhs.shape}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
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


def blocks(rows, weight):
    """Blocks of rows^T diag(weight) rows for rows (r, N, b) whose nonzeros lie in at most two
    neighbouring bodies (as `validate` guarantees): diagonal (N, b, b) and upper (N - 1, b, b)
    (body i with body i + 1).

    Each row's first nonzero body k (clamped to N - 2) is found in one pass over the rows, its
    2 b entries of bodies k, k + 1 are gathered and the outer products scattered into blocks k,
    k + 1: O(r b^2) arithmetic after an O(r N) scan, never the dense (N b)^2 product."""
    _, n, b = rows.shape
    w = jnp.asarray(weight, rows.dtype)
    if n == 1:
        return jnp.einsum("r,ri,rj->ij", w, rows[:, 0], rows[:, 0])[None], jnp.zeros((0, b, b), rows.dtype)
    first = jnp.argmax(jnp.any(rows != 0, axis=-1), axis=1)  # 0 for all-zero rows (they add 0)
    k = jnp.minimum(first, n - 2)
    ja = jnp.take_along_axis(rows, k[:, None, None], axis=1)[:, 0]  # (r, b) body k
    jb = jnp.take_along_axis(rows, (k + 1)[:, None, None], axis=1)[:, 0]  # (r, b) body k + 1
    wa = w[:, None] * ja
    aa = wa[:, :, None] * ja[:, None, :]
    bb = (w[:, None] * jb)[:, :, None] * jb[:, None, :]
    ab = wa[:, :, None] * jb[:, None, :]
    diag = jax.ops.segment_sum(aa, k, num_segments=n) + jax.ops.segment_sum(bb, k + 1, num_segments=n)
    upper = jax.ops.segment_sum(ab, k, num_segments=n - 1)
    return diag, upper


def blocks_dense(rows, weight):
    """Reference for `blocks` (any rows): the same blocks by einsum over all N bodies, O(r N b^2)."""
    diag = jnp.einsum("r,rni,rnj->nij", weight, rows, rows)
    upper = jnp.einsum("r,rni,rnj->nij", weight, rows[:, :-1], rows[:, 1:])
    return diag, upper


# ----------------------------------------------------------------------------------------------
# host-side validation of the chain structure
# ----------------------------------------------------------------------------------------------


def validate(m) -> None:
    """Raise ValueError naming the problem unless `m` (an mjx.Model or MjModel) is a chain of
    3-dof world-child bodies with only neighbour couplings, implicitfast, Newton, pyramidal cone.
    Host-side: reads static numpy fields only, so it runs once per trace inside jit."""
    nv = int(m.nv)
    if nv == 0 or nv % BLOCK:
        raise ValueError(f"chain_solver: nv must be a positive multiple of {BLOCK}, got nv={nv}")
    nb = nv // BLOCK
    if int(m.nbody) != nb + 1:
        raise ValueError(f"chain_solver: expected nv/3 = {nb} bodies besides the world, got {int(m.nbody) - 1}")
    if np.any(np.asarray(m.body_parentid)[1:] != 0):
        raise ValueError("chain_solver: every body must be a child of the world (flat layout); "
                         f"body_parentid = {np.asarray(m.body_parentid).tolist()}")
    want = 1 + np.arange(nv) // BLOCK
    if np.any(np.asarray(m.dof_bodyid) != want):
        raise ValueError("chain_solver: every body must own exactly 3 consecutive dofs in body order "
                         "(dof k in body k // 3)")
    if np.any(np.isin(np.asarray(m.jnt_type), (JointType.FREE, JointType.BALL))):
        raise ValueError("chain_solver: only slide and hinge joints are supported")
    if m.opt.integrator != IntegratorType.IMPLICITFAST:
        raise ValueError(f"chain_solver: integrator must be implicitfast, got {IntegratorType(m.opt.integrator).name}")
    if m.opt.solver != SolverType.NEWTON:
        raise ValueError(f"chain_solver: solver must be Newton, got {SolverType(m.opt.solver).name}")
    if m.opt.cone != ConeType.PYRAMIDAL:
        raise ValueError(f"chain_solver: cone must be pyramidal, got {ConeType(m.opt.cone).name}")
    if int(getattr(m, "nflex", 0)):
        raise ValueError("chain_solver: flex objects are not supported")

    def body_of_dof(dofs):
        return {int(x) for x in (np.asarray(dofs) // BLOCK + 1)}

    def check_bodies(bodies, what):
        b = sorted(x for x in bodies if x != 0)
        if b and b[-1] - b[0] > 1:
            raise ValueError(f"chain_solver: {what} couples non-neighbour bodies {b}")

    jnt_body = np.asarray(m.jnt_bodyid)
    for i, (t, o1, o2) in enumerate(zip(np.asarray(m.eq_type), np.asarray(m.eq_obj1id), np.asarray(m.eq_obj2id))):
        if t in (EqType.CONNECT, EqType.WELD):
            if int(np.asarray(m.eq_objtype)[i]) != int(mujoco.mjtObj.mjOBJ_BODY):
                raise ValueError(f"chain_solver: equality {i} must be defined by bodies, not sites")
            check_bodies({int(o1), int(o2)}, f"equality {i}")
        elif t == EqType.JOINT:
            check_bodies({int(jnt_body[o1])} | ({int(jnt_body[o2])} if o2 >= 0 else set()), f"equality {i}")
        else:
            raise ValueError(f"chain_solver: equality {i} of type {EqType(t).name} is not supported")

    wt, wo = np.asarray(m.wrap_type), np.asarray(m.wrap_objid)
    jnt_dof = np.asarray(m.jnt_dofadr)
    for t in range(int(m.ntendon)):
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        if np.any(wt[adr : adr + num] != WrapType.JOINT):
            raise ValueError(f"chain_solver: tendon {t} is not a fixed tendon")
        check_bodies(body_of_dof(jnt_dof[wo[adr : adr + num]]), f"tendon {t}")

    for a in range(int(m.nu)):
        trn = int(m.actuator_trntype[a])
        if trn in (TrnType.JOINT, TrnType.JOINTINPARENT):
            continue
        if trn == TrnType.TENDON:
            continue  # tendons are checked above
        raise ValueError(f"chain_solver: actuator {a} has transmission {TrnType(trn).name}; only joint/tendon")

    gbody = np.asarray(m.geom_bodyid)
    if not m.opt.disableflags & DisableBit.CONTACT:
        for g1, g2, _ in collision_driver.geom_pairs(m):
            check_bodies({int(gbody[g1]), int(gbody[g2])}, f"contact of geoms {g1} and {g2}")


# ----------------------------------------------------------------------------------------------
# the step
# ----------------------------------------------------------------------------------------------


def _m_index(m) -> np.ndarray:
    """(N, 3, 3) addresses of the 3x3 diagonal blocks of M in MJX's sparse qM (host, numpy)."""
    rowadr, rownnz, colind = np.asarray(m.M_rowadr), np.asarray(m.M_rownnz), np.asarray(m.M_colind)
    nb = m.nv // BLOCK
    idx = np.full((nb, BLOCK, BLOCK), -1, np.int64)
    for i in range(m.nv):
        for k in range(rownnz[i]):
            j = colind[rowadr[i] + k]
            if j // BLOCK != i // BLOCK:  # world-child bodies: M is block diagonal
                raise ValueError(f"chain_solver: mass matrix couples dofs {i} and {j} of different bodies")
            idx[i // BLOCK, i % BLOCK, j % BLOCK] = rowadr[i] + k
            idx[i // BLOCK, j % BLOCK, i % BLOCK] = rowadr[i] + k
    return idx  # -1: a structurally zero entry of a block


def mass_blocks(m, d) -> jax.Array:
    """(N, 3, 3) diagonal blocks of the mass matrix M (M is block diagonal for world-child bodies)."""
    nb = m.nv // BLOCK
    if support.is_sparse(m):
        idx = _m_index(m)
        qm = jnp.concatenate([d._impl.M, jnp.zeros(1, d._impl.M.dtype)])  # address -1 reads the zero
        return qm[np.where(idx < 0, qm.shape[0] - 1, idx)]
    full = d._impl.M.reshape(nb, BLOCK, nb, BLOCK)
    i = np.arange(nb)
    return full[i, :, i, :]


def _rows(x, nb):
    return x.reshape(x.shape[0], nb, BLOCK)


def _update_gradient(m, d, ctx, m_blocks, method):
    """As `solver._update_gradient` (Newton, pyramidal) with the block-tridiagonal Hessian."""
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    nb = m.nv // BLOCK
    diag, upper = blocks(_rows(d._impl.efc_J, nb), d._impl.efc_D * ctx.active)
    h_diag = _sym(m_blocks + diag)
    mgrad = tridiag_solve(h_diag, upper, grad.reshape(nb, BLOCK), method).reshape(-1)
    return ctx.replace(grad=grad, Mgrad=mgrad)


def solve(m, d, method: str = "pcr"):
    """`solver.solve` (Newton, pyramidal) with the block-tridiagonal Hessian solve; with
    iterations == 1 the unused final gradient update is skipped."""
    m_blocks = mass_blocks(m, d)

    def cond(ctx):
        improvement = solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = solver._rescale(m, d, math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx, with_gradient=True):
        ctx = solver._linesearch(m, d, ctx)
        ctx = solver._update_constraint(m, d, ctx)
        if with_gradient:
            ctx = _update_gradient(m, d, ctx, m_blocks, method)
            ctx = ctx.replace(search=-ctx.Mgrad)
        return ctx.replace(solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)

    ctx = solver.Context.create(m, d, grad=False)
    ctx = _update_gradient(m, d, ctx, m_blocks, method)
    ctx = ctx.replace(search=-ctx.Mgrad)
    if m.opt.iterations == 1:
        ctx = body(ctx, with_gradient=False)
    else:
        ctx = jax.lax.while_loop(cond, body, ctx)

    return d.tree_replace({
        "qfrc_constraint": ctx.qfrc_constraint,
        "qacc": ctx.qacc,
        "_impl.efc_force": ctx.efc_force,
    })


def implicit(m, d, method: str = "pcr"):
    """`forward.implicit` (implicitfast) with qm = M - dt qDeriv assembled in 3x3 blocks."""
    nb = m.nv // BLOCK
    dt = m.opt.timestep
    diag = mass_blocks(m, d)
    upper = jnp.zeros((nb - 1, BLOCK, BLOCK), diag.dtype)
    has_deriv = False
    if not m.opt.disableflags & DisableBit.ACTUATION:  # d qfrc_actuator / d qvel
        has_deriv = True
        if m.nu:
            affine_bias = m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE
            bias_vel = m.actuator_biasprm[:, 2] * affine_bias
            affine_gain = m.actuator_gaintype == mujoco.mjtGain.mjGAIN_AFFINE
            gain_vel = m.actuator_gainprm[:, 2] * affine_gain
            ctrl = d.ctrl.at[m.actuator_dyntype != mujoco.mjtDyn.mjDYN_NONE].set(d.act)
            vel = bias_vel + gain_vel * ctrl
            a_d, a_u = blocks(_rows(d._impl.actuator_moment, nb), vel)
            diag, upper = diag - dt * a_d, upper - dt * a_u
    if not m.opt.disableflags & DisableBit.DAMPER:  # d qfrc_passive / d qvel
        has_deriv = True
        diag = diag + dt * jax.vmap(jnp.diag)(m.dof_damping.reshape(nb, BLOCK))
        if m.ntendon:
            t_d, t_u = blocks(_rows(d._impl.ten_J, nb), m.tendon_damping)
            diag, upper = diag + dt * t_d, upper + dt * t_u
    if not m.opt.disableflags & (DisableBit.DAMPER | DisableBit.SPRING) and m.opt._impl.has_fluid_params:
        raise NotImplementedError("fluid drag not supported for implicitfast")

    qacc = d.qacc
    if has_deriv:
        qfrc = d.qfrc_smooth + d.qfrc_constraint
        qacc = tridiag_solve(diag, upper, qfrc.reshape(nb, BLOCK), method).reshape(-1)
    return forward._advance(m, d, d.act_dot, qacc)


def step(m: mjx.Model, d: mjx.Data, method: str = "pcr") -> mjx.Data:
    """Drop-in for `mjx.step` on a validated chain model (see `validate`): same physics, with the
    Newton Hessian and the implicitfast matrix solved block-tridiagonally (cost ~linear in N)."""
    validate(m)
    d = forward.fwd_position(m, d)
    d = sensor.sensor_pos(m, d)
    d = forward.fwd_velocity(m, d)
    d = sensor.sensor_vel(m, d)
    d = forward.fwd_actuation(m, d)
    d = forward.fwd_acceleration(m, d)
    if d._impl.efc_J.size == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = solve(m, d, method)
        d = sensor.sensor_acc(m, d)
    return implicit(m, d, method)


SOLVERS = ("chain", "mjx")


def physics_step(name: str):
    """The substep function of `SimConfig.solver`: "chain" (`step`) or "mjx" (`mjx.step`)."""
    if name == "chain":
        return step
    if name == "mjx":
        return mjx.step
    raise ValueError(f"SimConfig.solver must be one of {SOLVERS}, got {name!r}")
