"""Compressed constraint and tendon rows of a chain of 3-dof bodies, and the host-side checks.

Every row of the strand's constraint Jacobian (connect equalities, contacts) and tendon
Jacobian touches at most two neighbouring bodies, so J is stored as (r, 2, 3) values plus a
static first-body index known from the model (`layout`): J x is a gather and a 6-term dot,
J^T f a segment_sum (both as static slices: `fp_jax.sim.chain.static_index`), J^T D J a
block-tridiagonal matrix (`Rows.blocks`). `validate` refuses a model the compressed path cannot
represent, naming what is unsupported.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain import static_index as SI
from fp_jax.sim.chain.tridiag import BLOCK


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
        return jnp.sum(self.vals[:, 0] * SI.take(xb, k), -1) + jnp.sum(self.vals[:, 1] * SI.take(xb, k + 1), -1)

    def tdot(self, f):
        """J^T f for f (r,): (nv,)."""
        k, nb = self._idx(), self.nv // BLOCK
        seg = np.concatenate([k, k + 1])
        contrib = jnp.concatenate([self.vals[:, 0] * f[:, None], self.vals[:, 1] * f[:, None]])
        return SI.segment_sum(contrib, seg, nb).reshape(-1)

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
    if isinstance(first, np.ndarray):  # a static layout (`Rows`)
        return SI.segment_sum(aa, first, nb) + SI.segment_sum(bb, first + 1, nb), SI.segment_sum(ab, first, nb - 1)
    seg = jnp.concatenate([first, first + 1])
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
    if np.any(np.isin(np.asarray(m.jnt_type), (P.JointType.FREE, P.JointType.BALL))):
        raise ValueError("chain_solver: only slide and hinge joints are supported")
    if m.opt.integrator != P.IntegratorType.IMPLICITFAST:
        raise ValueError(f"chain_solver: integrator must be implicitfast, got {P.IntegratorType(m.opt.integrator).name}")
    if m.opt.solver != P.SolverType.NEWTON:
        raise ValueError(f"chain_solver: solver must be Newton, got {P.SolverType(m.opt.solver).name}")
    if m.opt.cone != P.ConeType.PYRAMIDAL:
        raise ValueError(f"chain_solver: cone must be pyramidal, got {P.ConeType(m.opt.cone).name}")
    if int(getattr(m, "nflex", 0)):
        raise ValueError("chain_solver: flex objects are not supported")
    if int(m.nsensor):
        raise ValueError("chain_solver: sensors are not supported (they may read the dense efc_J / ten_J)")
    if m.flg_gravcomp:
        raise ValueError("chain_solver: gravity compensation is not supported")
    if P.impl(m.opt).has_fluid_params:
        raise ValueError("chain_solver: fluid forces are not supported")
    flags = int(m.opt.disableflags)
    if not flags & P.DisableBit.FRICTIONLOSS and (
            np.any(P.impl(m).dof_hasfrictionloss) or np.any(P.impl(m).tendon_hasfrictionloss)):
        raise ValueError("chain_solver: constraint rows of type friction loss (dof or tendon) are not supported")
    if not flags & P.DisableBit.LIMIT and (np.any(np.asarray(m.jnt_limited)) or np.any(np.asarray(m.tendon_limited))):
        raise ValueError("chain_solver: constraint rows of type joint/tendon limit are not supported")

    def body_of_dof(dofs):
        return {int(x) for x in (np.asarray(dofs) // BLOCK + 1)}

    def check_bodies(bodies, what):
        b = sorted(x for x in bodies if x != 0)
        if b and b[-1] - b[0] > 1:
            raise ValueError(f"chain_solver: {what} couples non-neighbour bodies {b}")

    for i, (t, o1, o2) in enumerate(zip(np.asarray(m.eq_type), np.asarray(m.eq_obj1id), np.asarray(m.eq_obj2id))):
        if flags & P.DisableBit.EQUALITY:
            break
        if t != P.EqType.CONNECT:
            raise ValueError(f"chain_solver: constraint rows of equality {i} of type {P.EqType(t).name} are not "
                             "supported (only CONNECT)")
        if int(np.asarray(m.eq_objtype)[i]) != int(mujoco.mjtObj.mjOBJ_BODY):
            raise ValueError(f"chain_solver: equality {i} must be defined by bodies, not sites")
        check_bodies({int(o1), int(o2)}, f"equality {i}")

    wt, wo = np.asarray(m.wrap_type), np.asarray(m.wrap_objid)
    jnt_dof = np.asarray(m.jnt_dofadr)
    for t in range(int(m.ntendon)):
        adr, num = int(m.tendon_adr[t]), int(m.tendon_num[t])
        if np.any(wt[adr : adr + num] != P.WrapType.JOINT):
            raise ValueError(f"chain_solver: tendon {t} is not a fixed tendon")
        if len(set(wo[adr : adr + num].tolist())) != num:
            raise ValueError(f"chain_solver: fixed tendon {t} names a joint twice")
        check_bodies(body_of_dof(jnt_dof[wo[adr : adr + num]]), f"tendon {t}")

    for a in range(int(m.nu)):
        trn = int(m.actuator_trntype[a])
        if trn not in (P.TrnType.JOINT, P.TrnType.JOINTINPARENT):
            raise ValueError(f"chain_solver: actuator {a} has transmission {P.TrnType(trn).name}; only joint")

    if not flags & P.DisableBit.CONTACT and not flags & P.DisableBit.CONSTRAINT:
        numeric = P.numeric
        if numeric(m, "max_geom_pairs") > -1 or numeric(m, "max_contact_points") > -1:
            raise ValueError("chain_solver: max_geom_pairs / max_contact_points are not supported "
                             "(contacts must map to bodies statically)")
        gbody = np.asarray(m.geom_bodyid)
        for g1, g2, _ in P.geom_pairs(m):
            check_bodies({int(gbody[g1]), int(gbody[g2])}, f"contact of geoms {g1} and {g2}")
        bad = sorted({int(c) for c in P.make_condim(m)} - {1, 3})
        if bad:
            raise ValueError(f"chain_solver: constraint rows of contacts with condim {bad} are not supported "
                             "(only 1 and 3)")


def _contact_geoms(m) -> np.ndarray:
    """(ncon, 2) geom ids of MJX's contacts in `collision_driver.collision`'s order (host)."""
    if m.opt.disableflags & P.DisableBit.CONTACT:
        return np.zeros((0, 2), int)
    by_dim = {}
    for key, ids in P.geom_groups(m).items():
        ncon = P.COLLISION_FUNC[key.types].ncon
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
    eq = np.nonzero(np.asarray(m.eq_type) == P.EqType.CONNECT)[0]
    if flags & (P.DisableBit.EQUALITY | P.DisableBit.CONSTRAINT):
        eq = eq[:0]
    b1, b2 = np.asarray(m.eq_obj1id)[eq], np.asarray(m.eq_obj2id)[eq]
    k, oh1, oh2 = _slots(b1, b2, nb)
    out["connect"] = {"eq": eq, "b1": b1, "b2": b2, "oh1": oh1, "oh2": oh2}
    out["first"].append(np.repeat(k, 3))
    geoms = _contact_geoms(m) if not flags & P.DisableBit.CONSTRAINT else np.zeros((0, 2), int)
    dims = P.make_condim(m) if geoms.size else np.zeros(0, int)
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
