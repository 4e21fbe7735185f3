"""A linear-cost `mjx.step` for chains of 3-dof bodies (issue #2: cost per step at most linear in N).

For a model whose N bodies are each a child of the world with 3 dofs (dof k belongs to body k // 3)
and whose couplings (equality constraints, contacts, tendons) join a body only to the world, itself
or a neighbour, every constraint row and every tendon row touches at most two neighbouring bodies,
and every matrix MJX factorises in a Newton step with `implicitfast` is block-tridiagonal with 3x3
blocks: the Newton Hessian H = M + J^T diag(D * active) J and qm = M - dt * qDeriv.

MJX (3.17) builds J densely (nefc x nv, one `support.jac` over all bodies per row), multiplies with
it densely (J x, J^T f, ten_J^T f, ten_J^T A ten_J), and factorises H and qm densely (nv^3). `step`
runs MJX's own pipeline where it is already linear (kinematics, com, crb, sparse factor_m,
collision, com_vel, rne, actuation, line search, constraint update, warm start, `_advance`) and
replaces the rest:

* `Rows`: J as (nefc, 2, 3) values + a static first-body index derived on the host from the
  model (`layout`: which connect / contact / tendon made the row, in MJX's row order); J x is a
  gather and a 6-term dot, J^T f a segment_sum. `make_constraint` builds the rows directly
  (connect equalities, frictionless and condim-3 pyramidal contacts, MJX's impedance / aref / D
  math and masking of inactive rows); `tendon`, `tendon_armature`, `passive`, `xfrc_accumulate`
  do the same for fixed tendons and applied forces. MJX's solver functions run with a `Rows`
  standing in for efc_J (it supports `@` and `.T @`).
* The Hessian and qm are assembled in blocks and solved block-tridiagonally (parallel cyclic
  reduction: ceil(log2 N) levels of batched 3x3 Cholesky solves, reverse-differentiable). With
  `iterations == 1` the unused final gradient update of MJX's solver body is skipped.

Same physics, same float32 arithmetic up to rounding. d._impl.efc_J and d._impl.ten_J are passed
through unchanged (never materialised in the step); `Rows.dense` rebuilds them for checks.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import (
    collision_driver,
    constraint,
    forward,
    math,
    smooth,
    solver,
    support,
)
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


# ----------------------------------------------------------------------------------------------
# compressed rows: every row touches at most two neighbouring bodies
# ----------------------------------------------------------------------------------------------


@struct.dataclass
class Rows:
    """Compressed rows of a (r, nv) matrix whose nonzeros lie in two neighbouring bodies.

    vals: (r, 2, 3) entries of row q in the 3 dofs of bodies first[q] and first[q] + 1 (chain
    body indices: MuJoCo body id - 1). first: static (r,) ints in [0, N - 2], known on the host
    from the model (which equality / contact / tendon made the row), never from the values.
    Matvecs are a gather and a 6-term dot (`dot`) and a segment_sum (`tdot`): O(r), not O(r nv).
    `@` and `.T @` work like the dense matrix, so MJX's solver code can use a Rows as efc_J.
    """

    vals: jax.Array
    first: tuple = struct.field(pytree_node=False)
    nv: int = struct.field(pytree_node=False)

    @property
    def shape(self):
        return (len(self.first), self.nv)

    @property
    def size(self):
        return len(self.first) * self.nv

    def _idx(self):
        return np.asarray(self.first, np.int32).reshape(-1)

    def dot(self, x):
        """J x for x (nv,): (r,)."""
        k = self._idx()
        xb = x.reshape(self.nv // BLOCK, BLOCK)
        return jnp.sum(self.vals[:, 0] * xb[k], -1) + jnp.sum(self.vals[:, 1] * xb[k + 1], -1)

    def tdot(self, f):
        """J^T f for f (r,): (nv,)."""
        k, nb = self._idx(), self.nv // BLOCK
        seg = np.concatenate([k, k + 1])
        contrib = jnp.concatenate([self.vals[:, 0] * f[:, None], self.vals[:, 1] * f[:, None]])
        return jax.ops.segment_sum(contrib, seg, num_segments=nb).reshape(-1)

    def dense(self):
        """The (r, nv) matrix (for tests and API compatibility; O(r nv))."""
        r, nb = len(self.first), self.nv // BLOCK
        out = jnp.zeros((r, nb, BLOCK), self.vals.dtype)
        q, k = np.arange(r), self._idx()
        out = out.at[q, k].add(self.vals[:, 0]).at[q, k + 1].add(self.vals[:, 1])
        return out.reshape(r, self.nv)

    def blocks(self, weight):
        """Blocks of J^T diag(weight) J: diagonal (N, 3, 3) and upper (N - 1, 3, 3)."""
        return _blocks_compact(self.vals, self._idx(), weight, self.nv // BLOCK)

    def __matmul__(self, x):
        return self.dot(x)

    @property
    def T(self):
        """For `rows.T @ f` (MJX's solver writes efc_J.T @ efc_force)."""
        return _RowsT(self)


class _RowsT:
    """`rows.T`, only for `rows.T @ f` (MJX's `_update_constraint`)."""

    def __init__(self, rows):
        self.rows = rows

    def __matmul__(self, f):
        return self.rows.tdot(f)


def _blocks_compact(vals, first, weight, nb):
    w = jnp.asarray(weight, vals.dtype)
    ja, jb = vals[:, 0], vals[:, 1]
    wa = w[:, None] * ja
    aa = wa[:, :, None] * ja[:, None, :]
    bb = (w[:, None] * jb)[:, :, None] * jb[:, None, :]
    ab = wa[:, :, None] * jb[:, None, :]
    seg = np.concatenate([first, first + 1]) if isinstance(first, np.ndarray) else jnp.concatenate([first, first + 1])
    diag = jax.ops.segment_sum(jnp.concatenate([aa, bb]), seg, num_segments=nb)
    upper = jax.ops.segment_sum(ab, first, num_segments=nb - 1)
    return diag, upper


def compress(dense, first) -> Rows:
    """Rows from a dense (r, nv) matrix and its static first-body index (a gather, O(r))."""
    first = np.asarray(first, np.int32).reshape(-1)
    nb = dense.shape[1] // BLOCK
    x = dense.reshape(dense.shape[0], nb, BLOCK)
    q = np.arange(dense.shape[0])
    vals = jnp.stack([x[q, first], x[q, first + 1]], 1)
    return Rows(vals=vals, first=tuple(int(v) for v in first), nv=int(dense.shape[1]))


def blocks(rows, weight):
    """Blocks of rows^T diag(weight) rows for dense rows (r, N, b) whose nonzeros lie in at most
    two neighbouring bodies: diagonal (N, b, b) and upper (N - 1, b, b) (body i with i + 1).
    Finds each row's first nonzero body from the values (an O(r N) pass; the step itself uses
    `Rows`, whose index is static)."""
    _, n, b = rows.shape
    w = jnp.asarray(weight, rows.dtype)
    if n == 1:
        return jnp.einsum("r,ri,rj->ij", w, rows[:, 0], rows[:, 0])[None], jnp.zeros((0, b, b), rows.dtype)
    first = jnp.argmax(jnp.any(rows != 0, axis=-1), axis=1)  # 0 for all-zero rows (they add 0)
    k = jnp.minimum(first, n - 2)
    ja = jnp.take_along_axis(rows, k[:, None, None], axis=1)[:, 0]
    jb = jnp.take_along_axis(rows, (k + 1)[:, None, None], axis=1)[:, 0]
    return _blocks_compact(jnp.stack([ja, jb], 1), k, w, n)


def blocks_dense(rows, weight):
    """Reference for `blocks` (any rows): the same blocks by einsum over all N bodies, O(r N b^2)."""
    diag = jnp.einsum("r,rni,rnj->nij", weight, rows, rows)
    upper = jnp.einsum("r,rni,rnj->nij", weight, rows[:, :-1], rows[:, 1:])
    return diag, upper


# ----------------------------------------------------------------------------------------------
# host-side validation and row layout
# ----------------------------------------------------------------------------------------------


def validate(m) -> None:
    """Raise ValueError naming the problem unless `m` (an mjx.Model or MjModel) is a chain of
    >= 2 world-child bodies of 3 slide/hinge dofs with only neighbour couplings, implicitfast,
    Newton, pyramidal cone, whose constraint rows are all of a type `make_constraint` builds
    (connect equalities by body, frictionless and condim-3 contacts), fixed tendons only, no
    sensors, gravity compensation, fluid forces or tendon actuators.
    Host-side: reads static numpy fields only, so it runs once per trace inside jit."""
    if isinstance(m, mujoco.MjModel):
        m = mjx.put_model(m)
    nv = int(m.nv)
    if nv == 0 or nv % BLOCK:
        raise ValueError(f"chain_solver: nv must be a positive multiple of {BLOCK}, got nv={nv}")
    nb = nv // BLOCK
    if nb < 2:
        raise ValueError(f"chain_solver: needs at least 2 bodies (nv >= 6), got nv={nv}")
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
    if int(m.nsensor):
        raise ValueError("chain_solver: sensors are not supported (they may read the dense efc_J / ten_J)")
    if m.flg_gravcomp:
        raise ValueError("chain_solver: gravity compensation is not supported")
    if m.opt._impl.has_fluid_params:
        raise ValueError("chain_solver: fluid forces are not supported")
    flags = int(m.opt.disableflags)
    if not flags & DisableBit.FRICTIONLOSS and (
            np.any(m._impl.dof_hasfrictionloss) or np.any(m._impl.tendon_hasfrictionloss)):
        raise ValueError("chain_solver: constraint rows of type friction loss (dof or tendon) are not supported")
    if not flags & DisableBit.LIMIT and (np.any(np.asarray(m.jnt_limited)) or np.any(np.asarray(m.tendon_limited))):
        raise ValueError("chain_solver: constraint rows of type joint/tendon limit are not supported")

    def body_of_dof(dofs):
        return {int(x) for x in (np.asarray(dofs) // BLOCK + 1)}

    def check_bodies(bodies, what):
        b = sorted(x for x in bodies if x != 0)
        if b and b[-1] - b[0] > 1:
            raise ValueError(f"chain_solver: {what} couples non-neighbour bodies {b}")

    for i, (t, o1, o2) in enumerate(zip(np.asarray(m.eq_type), np.asarray(m.eq_obj1id), np.asarray(m.eq_obj2id))):
        if flags & DisableBit.EQUALITY:
            break
        if t != EqType.CONNECT:
            raise ValueError(f"chain_solver: constraint rows of equality {i} of type {EqType(t).name} are not "
                             "supported (only CONNECT)")
        if int(np.asarray(m.eq_objtype)[i]) != int(mujoco.mjtObj.mjOBJ_BODY):
            raise ValueError(f"chain_solver: equality {i} must be defined by bodies, not sites")
        check_bodies({int(o1), int(o2)}, f"equality {i}")

    wt, wo = np.asarray(m.wrap_type), np.asarray(m.wrap_objid)
    jnt_dof = np.asarray(m.jnt_dofadr)
    for t in range(int(m.ntendon)):
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        if np.any(wt[adr : adr + num] != WrapType.JOINT):
            raise ValueError(f"chain_solver: tendon {t} is not a fixed tendon")
        if len(set(wo[adr : adr + num].tolist())) != num:
            raise ValueError(f"chain_solver: fixed tendon {t} names a joint twice")
        check_bodies(body_of_dof(jnt_dof[wo[adr : adr + num]]), f"tendon {t}")

    for a in range(int(m.nu)):
        trn = int(m.actuator_trntype[a])
        if trn not in (TrnType.JOINT, TrnType.JOINTINPARENT):
            raise ValueError(f"chain_solver: actuator {a} has transmission {TrnType(trn).name}; only joint")

    if not flags & DisableBit.CONTACT and not flags & DisableBit.CONSTRAINT:
        numeric = collision_driver._numeric
        if numeric(m, "max_geom_pairs") > -1 or numeric(m, "max_contact_points") > -1:
            raise ValueError("chain_solver: max_geom_pairs / max_contact_points are not supported "
                             "(contacts must map to bodies statically)")
        gbody = np.asarray(m.geom_bodyid)
        for g1, g2, _ in collision_driver.geom_pairs(m):
            check_bodies({int(gbody[g1]), int(gbody[g2])}, f"contact of geoms {g1} and {g2}")
        bad = sorted({int(c) for c in collision_driver.make_condim(m)} - {1, 3})
        if bad:
            raise ValueError(f"chain_solver: constraint rows of contacts with condim {bad} are not supported "
                             "(only 1 and 3)")


def _contact_geoms(m) -> np.ndarray:
    """(ncon, 2) geom ids of MJX's contacts in `collision_driver.collision`'s order (host)."""
    if m.opt.disableflags & DisableBit.CONTACT:
        return np.zeros((0, 2), int)
    by_dim = {}
    for key, ids in collision_driver._geom_groups(m).items():
        ncon = collision_driver._COLLISION_FUNC[key.types].ncon
        by_dim.setdefault(key.condim, []).append(np.repeat(np.asarray(ids, int)[:, :2], ncon, axis=0))
    if not by_dim:
        return np.zeros((0, 2), int)
    return np.concatenate([g for k in sorted(by_dim) for g in by_dim[k]])


def _slots(b1, b2, nb):
    """First chain body k of rows between MuJoCo bodies b1, b2 (0 = world) and (r, 2) one-hot
    slot weights of each body (zero for the world). Host-side numpy."""
    c1, c2 = np.asarray(b1, np.int64) - 1, np.asarray(b2, np.int64) - 1
    big = 1 << 40
    lo = np.minimum(np.where(c1 >= 0, c1, big), np.where(c2 >= 0, c2, big))
    k = np.where(lo == big, 0, np.minimum(lo, nb - 2))
    oh1 = (c1[:, None] - k[:, None] == np.arange(2)[None]) & (c1[:, None] >= 0)
    oh2 = (c2[:, None] - k[:, None] == np.arange(2)[None]) & (c2[:, None] >= 0)
    return k, oh1.astype(np.float32), oh2.astype(np.float32)


def layout(m) -> dict:
    """Static row layout of the model (host): for connect equalities and contacts, the MuJoCo
    bodies of each object and the first chain body of each efc row, in MJX's row order
    (`constraint.make_constraint`: connect rows, then frictionless contacts, then condim-3
    pyramids), and the same for the fixed tendons' rows of ten_J."""
    nb = m.nv // BLOCK
    out = {"first": [], "nb": nb}
    flags = int(m.opt.disableflags)
    eq = np.nonzero(np.asarray(m.eq_type) == EqType.CONNECT)[0]
    if flags & (DisableBit.EQUALITY | DisableBit.CONSTRAINT):
        eq = eq[:0]
    b1, b2 = np.asarray(m.eq_obj1id)[eq], np.asarray(m.eq_obj2id)[eq]
    k, oh1, oh2 = _slots(b1, b2, nb)
    out["connect"] = {"eq": eq, "b1": b1, "b2": b2, "oh1": oh1, "oh2": oh2}
    out["first"].append(np.repeat(k, 3))
    geoms = _contact_geoms(m) if not flags & DisableBit.CONSTRAINT else np.zeros((0, 2), int)
    dims = collision_driver.make_condim(m) if geoms.size else np.zeros(0, int)
    gbody = np.asarray(m.geom_bodyid)
    for dim in (1, 3):
        sel = np.nonzero(dims == dim)[0]
        g = geoms[sel]
        b1, b2 = gbody[g[:, 0]], gbody[g[:, 1]]
        k, oh1, oh2 = _slots(b1, b2, nb)
        out[f"contact{dim}"] = {"con": sel, "b1": b1, "b2": b2, "oh1": oh1, "oh2": oh2}
        out["first"].append(np.repeat(k, 1 if dim == 1 else 4))
    out["first"] = np.concatenate(out["first"]).astype(np.int32)
    # fixed tendons: (ntendon, 2, 3) slots of each wrap's dof
    wo, prm_adr = np.asarray(m.wrap_objid), []
    t_first, t_q, t_s, t_c = [], [], [], []
    for t in range(int(m.ntendon)):
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        dofs = np.asarray(m.jnt_dofadr)[wo[adr : adr + num]]
        k = min(int(dofs.min()) // BLOCK, nb - 2)
        t_first.append(k)
        for w, dof in zip(range(adr, adr + num), dofs):
            t_q.append(t), t_s.append(int(dof) // BLOCK - k), t_c.append(int(dof) % BLOCK), prm_adr.append(w)
    out["tendon"] = {"first": np.asarray(t_first, np.int32), "q": np.asarray(t_q, int), "s": np.asarray(t_s, int),
                     "c": np.asarray(t_c, int), "wrap": np.asarray(prm_adr, int)}
    return out


# ----------------------------------------------------------------------------------------------
# position stage: tendons, tendon armature, constraint rows (all compressed)
# ----------------------------------------------------------------------------------------------


def _body_jac(m, d, body, point):
    """`support.jac` for world-child bodies: (k, 3 dofs, 3) point and rotation Jacobians of the
    own 3 dofs of MuJoCo bodies `body` (static (k,), 0 = world: zero) at points (k, 3) (m)."""
    nb = m.nv // BLOCK
    body = np.asarray(body, int)
    cd = d.cdof.reshape(nb, BLOCK, 6)[np.clip(body - 1, 0, nb - 1)]  # (k, 3, 6)
    offset = point - d.subtree_com[np.asarray(m.body_rootid)[body]]
    jacp = cd[..., 3:] + jnp.cross(cd[..., :3], offset[:, None, :])
    mask = (body > 0)[:, None, None]
    return jacp * mask, cd[..., :3] * mask


def tendon(m, d, lay=None):
    """`smooth.tendon` for fixed tendons: ten_length (m or rad) into d and the moment arms as
    `Rows` (ten_J compressed; d._impl.ten_J is left as it came in)."""
    if not m.ntendon:
        return d, Rows(vals=jnp.zeros((0, 2, BLOCK), d.qpos.dtype), first=(), nv=int(m.nv))
    lay = layout(m) if lay is None else lay
    t = lay["tendon"]
    wo = np.asarray(m.wrap_objid)[t["wrap"]]
    coef = m.wrap_prm[t["wrap"]]
    length = jax.ops.segment_sum(coef * d.qpos[np.asarray(m.jnt_qposadr)[wo]], t["q"], int(m.ntendon))
    vals = jnp.zeros((int(m.ntendon), 2, BLOCK), d.qpos.dtype).at[t["q"], t["s"], t["c"]].add(coef)
    rows = Rows(vals=vals, first=tuple(int(v) for v in t["first"]), nv=int(m.nv))
    return d.replace(ten_length=length), rows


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


def tendon_armature(m, d, ten: Rows):
    """`smooth.tendon_armature`: M += ten_J^T diag(armature) ten_J, from the compressed rows.
    Sparse M keeps only its own (within-body) entries, as MJX does; a dense M (nv < 60) gets the
    full product (neighbour blocks included)."""
    if not m.ntendon:
        return d
    diag, upper = ten.blocks(m.tendon_armature)
    if support.is_sparse(m):
        rowadr, rownnz, colind = np.asarray(m.M_rowadr), np.asarray(m.M_rownnz), np.asarray(m.M_colind)
        i = np.repeat(np.arange(m.nv), rownnz)
        j = colind[np.concatenate([np.arange(a, a + n) for a, n in zip(rowadr, rownnz)])]
        add = diag[i // BLOCK, i % BLOCK, j % BLOCK]
        return d.tree_replace({"_impl.M": d._impl.M + add})
    nb = m.nv // BLOCK
    full = jnp.zeros((nb, BLOCK, nb, BLOCK), diag.dtype)
    b = np.arange(nb)
    full = full.at[b, :, b, :].set(diag)
    full = full.at[b[:-1], :, b[1:], :].set(upper).at[b[1:], :, b[:-1], :].set(jnp.swapaxes(upper, -1, -2))
    return d.tree_replace({"_impl.M": d._impl.M + full.reshape(m.nv, m.nv)})


def _finish(m, d, j: Rows, pos_aref, pos_imp, invweight, solref, solimp, margin, frictionloss):
    """The row-wise tail of `constraint.make_constraint` (impedance, aref, D) on compressed rows."""
    jv = j.dot(d.qvel)

    def fn(jv, pos_aref, pos_imp, invweight, solref, solimp, margin, frictionloss):
        k, b, imp = constraint._kbi(m, solref, solimp, pos_imp)
        r = jnp.maximum(invweight * (1 - imp) / imp, mujoco.mjMINVAL)
        aref = -b * jv - k * imp * pos_aref
        return aref, r, pos_aref + margin, margin, frictionloss

    aref, r, pos, margin, frictionloss = jax.vmap(fn)(jv, pos_aref, pos_imp, invweight, solref, solimp, margin,
                                                      frictionloss)
    return d.tree_replace({
        "_impl.efc_D": 1 / r, "_impl.efc_aref": aref, "_impl.efc_pos": pos,
        "_impl.efc_margin": margin, "_impl.efc_frictionloss": frictionloss,
    })


def make_constraint(m, d, lay=None):
    """`constraint.make_constraint` for the rows `validate` admits (connect equalities, then
    frictionless and condim-3 pyramidal contacts, in MJX's order and with MJX's masking of
    inactive rows), with J built compressed: returns (d with efc_D, efc_aref, efc_pos, efc_margin,
    efc_frictionloss set, J as `Rows`). d._impl.efc_J is left as it came in (not materialised)."""
    lay = layout(m) if lay is None else lay
    dt = d.qpos.dtype
    parts = []  # (vals (r,2,3), pos_aref, pos_imp, invweight, solref (r,2), solimp (r,5), margin, frictionloss)

    c = lay["connect"]
    if c["eq"].size:
        eq = c["eq"]
        data = m.eq_data[eq]
        pos1 = jnp.einsum("kij,kj->ki", d.xmat[c["b1"]], data[:, 0:3]) + d.xpos[c["b1"]]
        pos2 = jnp.einsum("kij,kj->ki", d.xmat[c["b2"]], data[:, 3:6]) + d.xpos[c["b2"]]
        pos = pos1 - pos2
        jp1, _ = _body_jac(m, d, c["b1"], pos1)
        jp2, _ = _body_jac(m, d, c["b2"], pos2)
        # row x of an equality: slot s holds oh1[s] jacp1[:, x] - oh2[s] jacp2[:, x]
        vals = (c["oh1"][:, None, :, None] * jnp.swapaxes(jp1, 1, 2)[:, :, None, :]
                - c["oh2"][:, None, :, None] * jnp.swapaxes(jp2, 1, 2)[:, :, None, :])  # (k, 3, 2, 3)
        active = d.eq_active[eq].astype(dt)
        pos_imp = jax.vmap(math.norm)(pos)
        invw = m.body_invweight0[c["b1"], 0] + m.body_invweight0[c["b2"], 0]
        a3 = active[:, None]
        rep = lambda x: jnp.repeat(x * active.reshape((-1,) + (1,) * (x.ndim - 1)), 3, axis=0)
        parts.append((
            (vals * a3[:, :, None, None]).reshape(-1, 2, BLOCK),
            (pos * a3).reshape(-1),
            rep(pos_imp), rep(invw), rep(m.eq_solref[eq]), rep(m.eq_solimp[eq]),
            jnp.zeros(3 * eq.size, dt), jnp.zeros(3 * eq.size, dt),
        ))

    con = d._impl.contact
    for dim in (1, 3):
        cc = lay[f"contact{dim}"]
        if not cc["con"].size:
            continue
        sel = cc["con"]
        cpos, frame = con.pos[sel], con.frame[sel]
        dist, margin_c = con.dist[sel], con.includemargin[sel]
        friction, solref, solimp = con.friction[sel], con.solref[sel], con.solimp[sel]
        pos = dist - margin_c
        active = (pos < 0).astype(dt)
        jp1, _ = _body_jac(m, d, cc["b1"], cpos)
        jp2, _ = _body_jac(m, d, cc["b2"], cpos)
        jd = (cc["oh2"][:, :, None, None] * jp2[:, None] - cc["oh1"][:, :, None, None] * jp1[:, None])  # (k,2,3d,3x)
        diff = jnp.einsum("kfx,ksdx->kfsd", frame, jd)  # frame @ (jac2p - jac1p).T, per slot
        invw = m.body_invweight0[cc["b1"], 0] + m.body_invweight0[cc["b2"], 0]
        if dim == 1:
            j = diff[:, :1]
        else:
            fri = jnp.repeat(friction[:, :2], 2, axis=1).at[:, 1::2].mul(-1)  # (k, 4)
            j = diff[:, :1] + jnp.repeat(diff[:, 1:3], 2, axis=1) * fri[:, :, None, None]
            f0 = fri[:, 0]
            invw = invw + f0 * f0 * invw
            invw = invw * 2 * f0 * f0 / m.opt.impratio
        nr = j.shape[1]
        rep = lambda x, nr=nr: jnp.repeat(x, nr, axis=0)
        parts.append((
            (j * active[:, None, None, None]).reshape(-1, 2, BLOCK),
            rep(pos * active), rep(pos), rep(invw), rep(solref), rep(solimp), rep(margin_c),
            jnp.zeros(nr * sel.size, dt),
        ))

    if not parts:
        return d, Rows(vals=jnp.zeros((0, 2, BLOCK), dt), first=(), nv=int(m.nv))
    cat = [jnp.concatenate(x) for x in zip(*parts)]
    if cat[0].shape[0] != int(d._impl.nefc):
        raise ValueError(f"chain_solver: built {cat[0].shape[0]} constraint rows, MJX's data has nefc="
                         f"{int(d._impl.nefc)} (a row type the compressed path does not know)")
    rows = Rows(vals=cat[0], first=tuple(int(v) for v in lay["first"]), nv=int(m.nv))
    return _finish(m, d, rows, *cat[1:]), rows


def fwd_position(m, d, lay=None):
    """`forward.fwd_position` with compressed tendon and constraint Jacobians.
    Returns (d, efc rows, tendon rows)."""
    lay = layout(m) if lay is None else lay
    d = smooth.kinematics(m, d)
    d = smooth.com_pos(m, d)
    d = smooth.camlight(m, d)
    d, ten = tendon(m, d, lay)
    d = smooth.crb(m, d)
    d = tendon_armature(m, d, ten)
    d = smooth.factor_m(m, d)
    d = collision_driver.collision(m, d)
    d, efc = make_constraint(m, d, lay)
    d = smooth.transmission(m, d)
    return d, efc, ten


# ----------------------------------------------------------------------------------------------
# velocity and acceleration stages
# ----------------------------------------------------------------------------------------------


def passive(m, d, ten: Rows):
    """`passive.passive` for slide/hinge joints and fixed tendons (no gravcomp, no fluid)."""
    if m.opt.disableflags & (DisableBit.SPRING | DisableBit.DAMPER):
        return d.replace(qfrc_passive=jnp.zeros(m.nv), qfrc_gravcomp=jnp.zeros(m.nv))
    jnt = np.asarray(m.dof_jntid)
    qadr = np.asarray(m.jnt_qposadr)[jnt]
    qfrc = -m.jnt_stiffness[jnt] * (d.qpos[qadr] - m.qpos_spring[qadr])
    qfrc -= m.dof_damping * d.qvel
    if m.ntendon:
        below, above = m.tendon_lengthspring.T - d.ten_length
        frc_spring = jnp.where(below > 0, m.tendon_stiffness * below, 0)
        frc_spring = jnp.where(above < 0, m.tendon_stiffness * above, frc_spring)
        frc_damper = -m.tendon_damping * d._impl.ten_velocity
        qfrc += ten.tdot(frc_spring + frc_damper)
    return d.replace(qfrc_passive=qfrc, qfrc_gravcomp=jnp.zeros(m.nv))


def fwd_velocity(m, d, ten: Rows):
    """`forward.fwd_velocity`; tendon velocities and forces from the compressed ten_J. The tendon
    bias (armature x d ten_J/dt qdot) of fixed tendons is exactly zero and skipped."""
    d = d.tree_replace({
        "_impl.actuator_velocity": d._impl.actuator_moment @ d.qvel,
        "_impl.ten_velocity": ten.dot(d.qvel) if m.ntendon else d._impl.ten_velocity,
    })
    d = smooth.com_vel(m, d)
    d = passive(m, d, ten)
    return smooth.rne(m, d)


def xfrc_accumulate(m, d):
    """`support.xfrc_accumulate` for world-child bodies: each body's applied force (N) and
    torque (N m) at its centre of mass act on its own 3 dofs only."""
    body = np.arange(1, m.nbody)
    jacp, jacr = _body_jac(m, d, body, d.xipos[1:])
    f, t = d.xfrc_applied[1:, :3], d.xfrc_applied[1:, 3:]
    return (jnp.einsum("kdx,kx->kd", jacp, f) + jnp.einsum("kdx,kx->kd", jacr, t)).reshape(-1)


def fwd_acceleration(m, d):
    """`forward.fwd_acceleration` with the per-body applied forces."""
    qfrc_applied = d.qfrc_applied + xfrc_accumulate(m, d)
    qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + qfrc_applied
    return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=smooth.solve_m(m, d, qfrc_smooth))


# ----------------------------------------------------------------------------------------------
# constraint solve and integration
# ----------------------------------------------------------------------------------------------


def mass_tridiag(m, d):
    """Blocks of M: diagonal (N, 3, 3) and upper (N - 1, 3, 3) (nonzero only for a dense M
    with tendon armature; MJX's sparse M keeps within-body entries only)."""
    nb = m.nv // BLOCK
    if support.is_sparse(m):
        idx = _m_index(m)
        qm = jnp.concatenate([d._impl.M, jnp.zeros(1, d._impl.M.dtype)])  # address -1 reads the zero
        return qm[np.where(idx < 0, qm.shape[0] - 1, idx)], jnp.zeros((nb - 1, BLOCK, BLOCK), qm.dtype)
    full = d._impl.M.reshape(nb, BLOCK, nb, BLOCK)
    i = np.arange(nb)
    return full[i, :, i, :], full[i[:-1], :, i[1:], :]


def mass_blocks(m, d) -> jax.Array:
    """(N, 3, 3) diagonal blocks of the mass matrix M."""
    return mass_tridiag(m, d)[0]


def _update_gradient(m, d, ctx, m_tri, efc: Rows, method):
    """As `solver._update_gradient` (Newton, pyramidal) with the block-tridiagonal Hessian."""
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    nb = m.nv // BLOCK
    diag, upper = efc.blocks(d._impl.efc_D * ctx.active)
    h_diag = _sym(m_tri[0] + diag)
    mgrad = tridiag_solve(h_diag, m_tri[1] + upper, grad.reshape(nb, BLOCK), method).reshape(-1)
    return ctx.replace(grad=grad, Mgrad=mgrad)


def solve(m, d, method: str = "pcr", efc: Rows | None = None):
    """`solver.solve` (Newton, pyramidal) with the block-tridiagonal Hessian solve and the
    compressed J in every matvec (MJX's own Context / line search / constraint update run with
    `efc` standing in for efc_J); with iterations == 1 the unused final gradient update is
    skipped. `efc` None: compressed from d._impl.efc_J with the model's static row layout."""
    if efc is None:
        efc = compress(d._impl.efc_J, layout(m)["first"])
    efc_j = d._impl.efc_J
    d = d.tree_replace({"_impl.efc_J": efc})
    m_tri = mass_tridiag(m, d)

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
            ctx = _update_gradient(m, d, ctx, m_tri, efc, method)
            ctx = ctx.replace(search=-ctx.Mgrad)
        return ctx.replace(solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = solver.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = solver.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)

    ctx = solver.Context.create(m, d, grad=False)
    ctx = _update_gradient(m, d, ctx, m_tri, efc, method)
    ctx = ctx.replace(search=-ctx.Mgrad)
    if m.opt.iterations == 1:
        ctx = body(ctx, with_gradient=False)
    else:
        ctx = jax.lax.while_loop(cond, body, ctx)

    return d.tree_replace({
        "_impl.efc_J": efc_j,
        "qfrc_constraint": ctx.qfrc_constraint,
        "qacc": ctx.qacc,
        "_impl.efc_force": ctx.efc_force,
    })


def implicit(m, d, method: str = "pcr", ten: Rows | None = None):
    """`forward.implicit` (implicitfast) with qm = M - dt qDeriv assembled in 3x3 blocks.
    `ten` None: tendon rows compressed from d._impl.ten_J."""
    nb = m.nv // BLOCK
    dt = m.opt.timestep
    diag, upper = mass_tridiag(m, d)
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
            a_d, a_u = blocks(d._impl.actuator_moment.reshape(m.nu, nb, BLOCK), vel)
            diag, upper = diag - dt * a_d, upper - dt * a_u
    if not m.opt.disableflags & DisableBit.DAMPER:  # d qfrc_passive / d qvel
        has_deriv = True
        diag = diag + dt * jax.vmap(jnp.diag)(m.dof_damping.reshape(nb, BLOCK))
        if m.ntendon:
            if ten is None:
                ten = compress(d._impl.ten_J, layout(m)["tendon"]["first"])
            t_d, t_u = ten.blocks(m.tendon_damping)
            diag, upper = diag + dt * t_d, upper + dt * t_u
    if not m.opt.disableflags & (DisableBit.DAMPER | DisableBit.SPRING) and m.opt._impl.has_fluid_params:
        raise NotImplementedError("fluid drag not supported for implicitfast")

    qacc = d.qacc
    if has_deriv:
        qfrc = d.qfrc_smooth + d.qfrc_constraint
        qacc = tridiag_solve(diag, upper, qfrc.reshape(nb, BLOCK), method).reshape(-1)
    return forward._advance(m, d, d.act_dot, qacc)


def step(m: mjx.Model, d: mjx.Data, method: str = "pcr") -> mjx.Data:
    """Drop-in for `mjx.step` on a validated chain model (see `validate`): same physics, with
    every constraint / tendon Jacobian compressed (`Rows`) and the Newton Hessian and the
    implicitfast matrix solved block-tridiagonally: cost linear in N. d._impl.efc_J and
    d._impl.ten_J are passed through unchanged (never materialised; `Rows.dense` rebuilds them)."""
    validate(m)
    lay = layout(m)
    d, efc, ten = fwd_position(m, d, lay)
    d = fwd_velocity(m, d, ten)
    d = forward.fwd_actuation(m, d)
    d = fwd_acceleration(m, d)
    if efc.vals.shape[0] == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = solve(m, d, method, efc)
    return implicit(m, d, method, ten)


SOLVERS = ("chain", "mjx")


def physics_step(name: str):
    """The substep function of `SimConfig.solver`: "chain" (`step`) or "mjx" (`mjx.step`)."""
    if name == "chain":
        return step
    if name == "mjx":
        return mjx.step
    raise ValueError(f"SimConfig.solver must be one of {SOLVERS}, got {name!r}")
