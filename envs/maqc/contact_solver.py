"""MJX's forward pass for a scene of free bodies, solved body block by body block.

MJX's Newton solver (``mujoco/mjx/_src/solver.py``) factors the whole nv x nv Hessian
``H = M + J^T D J`` with one dense Cholesky per iteration. In the vision scene nv = 48 (4 drones
and 4 landmarks, all free bodies), and on a GPU those batched 48 x 48 factorisations and
triangular solves were the largest single cost of the env step (``docs/benchmarks.md``).

Here every body is a free joint hanging from the world, so ``M`` is block diagonal in 6 x 6
blocks, and ``J^T D J`` couples two bodies only through a contact pair between them. Landmarks
touch drones and the ground but never each other, so each landmark's block of ``H`` is coupled
to the drones alone: eliminating the landmarks first (a block Cholesky: their 6 x 6 blocks, then
the Schur complement on the drones' 6A x 6A block) solves the same system with a 24 x 24 dense
factorisation instead of 48 x 48; the mass matrix itself is factorised by its 6 x 6 blocks.
The same structure gives the contact rows cheaply (``contact_constraint``: each contact's two
bodies are known statically), and the Newton loop factorises once per iteration it takes
(``solve``). Iterations, tolerances, the line search and the constraint update are MJX's own
code. In exact arithmetic the result is MJX's; in float32 it differs by rounding
(``tests/test_env.py`` compares them).

The env's default (``contact_solve="blocks"``), as the faster one where measured (docs/physics.md).
``plan_for`` returns None (use ``mjx.forward``) for any model this does not fit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, sensor, smooth, support
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import solver as mjx_solver
from mujoco.mjx._src.types import ConeType, DisableBit, SolverType

HUB_SOLVES = ("library", "blocked")  # the hub's Cholesky: cuSOLVER / LAPACK, or by 6 x 6 blocks
NEWTON_LOOPS = ("while", "fixed")  # MJX's loop, stopping when every env converged; or a fixed count


@dataclasses.dataclass(frozen=True)
class BlockPlan:
    """Static dof layout: a dense hub (the drones) and leaf bodies coupled to the hub only."""

    hub: int  # the first `hub` dofs form the dense block
    num_leaves: int  # 6-dof leaf bodies, one after the other from dof `hub` on
    hub_solve: str = "library"  # one of HUB_SOLVES
    # (body1, body2) of each contact MJX's collision emits, in its order (0 = the world), where the
    # only constraint rows are condim-3 pyramidal contacts: then ``contact_constraint`` builds
    # them; None: MJX's ``make_constraint``
    contact_bodies: tuple[tuple[int, int], ...] | None = None
    # "while": MJX's while_loop, which stops once every env of a batch has converged (under vmap
    # the GPU hands the loop predicate to the host after each iteration); "fixed": always
    # ``opt.iterations`` iterations, each env keeping its values once it has converged (the
    # same iterates, with no device-to-host read in the step)
    newton_loop: str = "while"

    def __post_init__(self):
        if self.hub_solve not in HUB_SOLVES:
            raise ValueError(f"hub_solve={self.hub_solve!r} is not valid; allowed values: {HUB_SOLVES}")
        if self.newton_loop not in NEWTON_LOOPS:
            raise ValueError(f"newton_loop={self.newton_loop!r} is not valid; allowed values: {NEWTON_LOOPS}")


def plan_for(mj_model: mujoco.MjModel, hub_bodies: int, allow_no_leaves: bool = False) -> BlockPlan | None:
    """The block layout of ``mj_model``: bodies 1..hub_bodies are the hub, later bodies leaves.

    None unless every body is a free joint on the world (so M is block diagonal), the solver is
    Newton with pyramidal cones, and no candidate contact pair joins two leaf bodies. The plan
    also lists the contacts' bodies where ``contact_constraint`` can build the rows. A scene of
    the hub alone gets no plan (``mjx.forward`` runs) unless ``allow_no_leaves``: then the Hessian
    is the hub's dense one, as MJX's, and the rest of the block path applies.
    """
    m = mj_model
    nb = m.nbody - 1
    if nb < hub_bodies or (nb == hub_bodies and not allow_no_leaves) or m.opt.solver != mujoco.mjtSolver.mjSOL_NEWTON:
        return None
    if m.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL or m.nsensor or m.neq or m.ntendon:
        return None
    free = int(mujoco.mjtJoint.mjJNT_FREE)
    for b in range(1, m.nbody):
        if m.body_parentid[b] != 0 or m.body_jntnum[b] != 1 or m.jnt_type[m.body_jntadr[b]] != free:
            return None
        if m.body_dofadr[b] != 6 * (b - 1):
            return None
    pairs = np.array([(g1, g2) for g1, g2, _ in collision_driver.geom_pairs(m)], np.int64).reshape(-1, 2)
    bodies = np.asarray(m.geom_bodyid)[pairs]  # [candidate pairs, 2]
    leaf = bodies > hub_bodies
    if np.any(leaf[:, 0] & leaf[:, 1] & (bodies[:, 0] != bodies[:, 1])):
        return None
    return BlockPlan(hub=6 * hub_bodies, num_leaves=nb - hub_bodies, contact_bodies=_contact_bodies(m))


def _contact_bodies(m: mujoco.MjModel) -> tuple[tuple[int, int], ...] | None:
    """The bodies of every contact ``collision_driver.collision`` emits, in its order (its
    function groups, each pair repeated once per contact point); None unless contacts are the
    only constraints, all of condim 3, with no cap on geom pairs or contact points."""
    off = mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    if m.npair or m.neq or m.ntendon or np.any(m.jnt_limited) or np.any(m.dof_frictionloss > 0) or m.opt.disableflags & off:
        return None
    if collision_driver._numeric(m, "max_geom_pairs") > -1 or collision_driver._numeric(m, "max_contact_points") > -1:
        return None
    bodies = []
    for key, pairs in collision_driver._geom_groups(m).items():
        if key.condim != 3:
            return None
        ncon = collision_driver._COLLISION_FUNC[key.types].ncon
        for g1, g2, _ in pairs:
            bodies += [(int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2]))] * ncon
    return tuple(bodies) or None


def _sym(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _small_cholesky(a: jax.Array) -> list:
    """Lower Cholesky factor of a stack of small SPD matrices a [L, n, n] as a list of rows of
    [L] entries, written out element by element (n = 6 here) so that XLA fuses it instead of
    calling a solver library per 6 x 6 block."""
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = a[:, j, j] - sum(low[j][k] * low[j][k] for k in range(j)) if j else a[:, j, j]
        low[j][j] = jnp.sqrt(diag)
        inv = 1.0 / low[j][j]
        for i in range(j + 1, n):
            off = a[:, i, j] - sum(low[i][k] * low[j][k] for k in range(j)) if j else a[:, i, j]
            low[i][j] = off * inv
    return low


def _forward_sub(low: list, b: jax.Array) -> jax.Array:
    """``L^-1 b`` for the factor of ``_small_cholesky`` and b [L, n, k]."""
    y = []
    for i in range(len(low)):
        acc = b[:, i] - sum(low[i][k][:, None] * y[k] for k in range(i)) if i else b[:, i]
        y.append(acc / low[i][i][:, None])
    return jnp.stack(y, axis=1)


def _back_sub(low: list, y: jax.Array) -> jax.Array:
    """``L^-T y`` for the factor of ``_small_cholesky`` and y [L, n, k]."""
    n = len(low)
    x = [None] * n
    for i in reversed(range(n)):
        acc = y[:, i] - sum(low[k][i][:, None] * x[k] for k in range(i + 1, n)) if i < n - 1 else y[:, i]
        x[i] = acc / low[i][i][:, None]
    return jnp.stack(x, axis=1)


def _small_cholesky_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^-1 b`` for a stack of small SPD matrices a [L, n, n], b [L, n, k]."""
    low = _small_cholesky(a)
    return _back_sub(low, _forward_sub(low, b))


def _blocked_cholesky_solve(a: jax.Array, b: jax.Array, size: int = 6) -> jax.Array:
    """``a^-1 b`` for one SPD matrix a [n, n] (n a multiple of ``size``), b [n]: a right-looking
    block Cholesky whose diagonal blocks use the element-wise code above and whose panel and
    trailing updates are matrix products (a handful of fused kernels per block column)."""
    factors, panels = [], []  # per block column k: L_kk, and the panel below it (L_ik for i > k)
    trailing = a
    for k in range(a.shape[0] // size):
        low = _small_cholesky(trailing[None, :size, :size])
        panel = jnp.swapaxes(_forward_sub(low, trailing[None, :size, size:])[0], 0, 1)  # A_ik L_kk^-T
        trailing = trailing[size:, size:] - panel @ panel.T
        factors.append(low)
        panels.append(panel)
    y, rest = [], b
    for low, panel in zip(factors, panels):  # L y = b
        y.append(_forward_sub(low, rest[None, :size, None])[0, :, 0])
        rest = rest[size:] - panel @ y[-1]
    x = []
    for low, panel, y_k in reversed(list(zip(factors, panels, y))):  # L^T x = y
        x_rest = jnp.concatenate(x[::-1]) if x else jnp.zeros((0,), b.dtype)
        x.append(_back_sub(low, (y_k - panel.T @ x_rest)[None, :, None])[0, :, 0])
    return jnp.concatenate(x[::-1])


def _gather_blocks(hess: jax.Array, plan: BlockPlan):
    """The blocks of ``hess`` that the elimination reads: hub [h, h], leaf diagonals [L, 6, 6] and
    leaf-hub couplings [L, 6, h] (the leaf-leaf blocks are zero by the plan's guard)."""
    h, n_leaf = plan.hub, plan.num_leaves
    leaf_rows = hess[h:]  # [6L, nv]
    h_leaf = jnp.stack([leaf_rows[6 * i : 6 * i + 6, h + 6 * i : h + 6 * i + 6] for i in range(n_leaf)])
    return hess[:h, :h], h_leaf, leaf_rows[:, :h].reshape(n_leaf, 6, h)


def hessian_solve(mass: jax.Array, jac: jax.Array, weight: jax.Array, rhs: jax.Array, plan: BlockPlan) -> jax.Array:
    """``(M + J^T diag(w) J)^{-1} rhs`` by eliminating the leaf blocks first.

    mass [nv, nv] (block diagonal), jac [nefc, nv], weight [nefc], rhs [nv]; the leaves are the
    6-dof blocks after the hub's ``plan.hub`` dofs. The Hessian is formed by one matrix product, as
    MJX does; every later step is a matrix product or element-wise code on 6 x 6 blocks, so that a
    batch of envs compiles to batched GEMMs and fused loops, not reductions over transposed slices.
    """
    h, n_leaf = plan.hub, plan.num_leaves
    hess = mass + (jac.T * weight) @ jac
    if n_leaf == 0:  # the hub alone
        hess = _sym(hess)
        if plan.hub_solve == "blocked":
            return _blocked_cholesky_solve(hess, rhs)
        return cho_solve(cho_factor(hess, lower=True), rhs)
    h_hub, h_leaf, h_cross = _gather_blocks(_sym(hess), plan)
    g_leaf = rhs[h:].reshape(n_leaf, 6)
    # Leaf solves: H_ll^-1 [H_lh | g_l], one multi-right-hand-side solve per leaf.
    x = _small_cholesky_solve(h_leaf, jnp.concatenate([h_cross, g_leaf[..., None]], -1))
    x_cross, y_leaf = x[..., :h].reshape(6 * n_leaf, h), x[..., h].reshape(6 * n_leaf)
    h_cross = h_cross.reshape(6 * n_leaf, h)
    schur = _sym(h_hub - h_cross.T @ x_cross)
    g_hub = rhs[:h] - h_cross.T @ y_leaf
    if plan.hub_solve == "blocked":
        x_hub = _blocked_cholesky_solve(schur, g_hub)
    else:
        x_hub = cho_solve(cho_factor(schur, lower=True), g_hub)
    x_leaf = y_leaf - x_cross @ x_hub
    return jnp.concatenate([x_hub, x_leaf])


def _gradient(d, ctx):
    """The Newton cost's gradient (cheap: three vectors), as MJX's ``_update_gradient`` forms it."""
    return ctx.replace(grad=ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint)


def _newton_direction(m, d, ctx, plan: BlockPlan):
    """``Mgrad = H^-1 grad`` and the search direction ``-Mgrad``, MJX's Newton step (pyramidal
    cones) with ``hessian_solve``."""
    with jax.named_scope("_update_gradient"):
        mgrad = hessian_solve(support.full_m(m, d), d._impl.efc_J, d._impl.efc_D * ctx.active, ctx.grad, plan)
        return ctx.replace(Mgrad=mgrad, search=-mgrad)


def solve(m, d, plan: BlockPlan):
    """MJX's ``solver.solve`` for Newton / pyramidal cones, with the block Hessian solve.

    The same iterates as MJX's, in two places computed more cheaply:

    * MJX factorises the Hessian at the end of every iteration for the next search direction,
      so the last factorisation is thrown away when the loop stops; here each iteration
      factorises at its start, once per iteration taken (at 8192 envs all envs stop after one
      iteration, which halves the factorisations: ``docs/physics.md``).
    * MJX builds the warm-start and the cold-start contexts to compare their costs, then builds
      the chosen one a third time; here the chosen one is selected.
    """
    if m.opt.solver != SolverType.NEWTON or m.opt.cone != ConeType.PYRAMIDAL:
        raise ValueError("the block Hessian solve is for the Newton solver with pyramidal cones")
    ctx_cls = mjx_solver.Context

    def cond(ctx):
        improvement = mjx_solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = mjx_solver._rescale(m, d, mjx_math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx):
        ctx = _newton_direction(m, d, ctx, plan)
        ctx = mjx_solver._linesearch(m, d, ctx)
        ctx = mjx_solver._update_constraint(m, d, ctx)
        return _gradient(d, ctx).replace(solver_niter=ctx.solver_niter + 1)

    if m.opt.disableflags & DisableBit.WARMSTART:
        ctx = ctx_cls.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
    else:
        warm = ctx_cls.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = ctx_cls.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        use_warm = warm.cost < smth.cost
        ctx = jax.tree.map(lambda w, s: jnp.where(use_warm, w, s), warm, smth)
    d = d.replace(qacc=ctx.qacc)
    ctx = _gradient(d, ctx)
    if m.opt.iterations == 1:
        ctx = body(ctx)
    elif plan.newton_loop == "fixed":  # what vmap makes of the while_loop, with a known trip count
        def masked(ctx, _):
            go = cond(ctx)
            return jax.tree.map(lambda new, old: jnp.where(go, new, old), body(ctx), ctx), None

        ctx, _ = jax.lax.scan(masked, ctx, None, length=m.opt.iterations)
    else:
        ctx = jax.lax.while_loop(cond, body, ctx)
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc, "_impl.efc_force": ctx.efc_force})


def _mass_blocks(m, d, num_bodies: int) -> jax.Array:
    """The 6 x 6 diagonal blocks [B, 6, 6] of the (block-diagonal) mass matrix."""
    full = support.full_m(m, d)
    return jnp.stack([full[6 * b : 6 * b + 6, 6 * b : 6 * b + 6] for b in range(num_bodies)])


def _point_jacobian(m, d, point, bodies: np.ndarray) -> jax.Array:
    """``support.jac``'s translational Jacobian of ``point`` [C, 3] on body ``bodies`` [C] (static),
    over that body's own 6 dofs only [C, 6, 3] (every body is a free joint on the world, so no
    other dof moves it; the world, body 0, gives zeros)."""
    cdof = d.cdof.reshape(-1, 6, 6)[np.maximum(bodies - 1, 0)]  # [C, 6 dofs, 6]
    offset = point - d.subtree_com[np.asarray(m.body_rootid)[bodies]]
    jacp = cdof[..., 3:] + jnp.cross(cdof[..., :3], offset[:, None, :])
    return jnp.where((bodies > 0)[:, None, None], jacp, 0.0)


def contact_constraint(m, d, plan: BlockPlan):
    """MJX's ``make_constraint`` for a scene whose only constraints are condim-3 pyramidal
    contacts between free bodies (``plan.contact_bodies``), with the bodies known statically.

    MJX finds each contact's bodies at run time and builds two point Jacobians over all nv dofs
    (48 in the vision scene) per contact; here they are built over the two bodies' 12 dofs and
    placed in the dense ``efc_J`` by static masks (on a GPU this made the physics 25 % faster,
    on the 2-core CPU 8 % slower: ``docs/physics.md``). The rows, their order and every formula are
    MJX's (``constraint._efc_contact_pyramidal``, ``make_constraint``); ``tests/test_env.py``
    compares the outputs.
    """
    con = d._impl.contact
    b1, b2 = (np.array([pair[k] for pair in plan.contact_bodies]) for k in (0, 1))
    n_con, n_body = len(b1), m.nbody - 1
    pos = con.dist - con.includemargin
    active = pos < 0
    mu = con.friction[:, :2]
    fri = jnp.stack([mu[:, 0], -mu[:, 0], mu[:, 1], -mu[:, 1]], axis=1)  # [C, 4] pyramid edges

    def edges(jacp):  # frame @ jacp^T [C, 3, 6], then the 4 edge rows [C, 4, 6]
        diff = [sum(con.frame[:, i, k, None] * jacp[..., k] for k in range(3)) for i in range(3)]
        rows = jnp.stack([diff[0] + diff[1] * fri[:, 0:1], diff[0] + diff[1] * fri[:, 1:2],
                          diff[0] + diff[2] * fri[:, 2:3], diff[0] + diff[2] * fri[:, 3:4]], axis=1)
        return rows * active[:, None, None]

    j1 = edges(-_point_jacobian(m, d, con.pos, b1))  # MJX: frame @ (jac2 - jac1)
    j2 = edges(_point_jacobian(m, d, con.pos, b2))
    on1 = (b1[:, None] == np.arange(1, n_body + 1))[:, None, :, None]  # [C, 1, bodies, 1]
    on2 = (b2[:, None] == np.arange(1, n_body + 1))[:, None, :, None]
    jac = jnp.where(on1, j1[:, :, None, :], 0.0) + jnp.where(on2, j2[:, :, None, :], 0.0)
    qvel = d.qvel.reshape(n_body, 6)
    jv = jnp.sum(j1 * qvel[np.maximum(b1 - 1, 0)][:, None], -1) + jnp.sum(j2 * qvel[np.maximum(b2 - 1, 0)][:, None], -1)

    invweight = m.body_invweight0[b1, 0] + m.body_invweight0[b2, 0]
    invweight = invweight + fri[:, 0] * fri[:, 0] * invweight
    invweight = invweight * 2 * fri[:, 0] * fri[:, 0] / m.opt.impratio
    rows = lambda x: jnp.repeat(x, 4, axis=0)  # noqa: E731  one value per contact -> per row
    pos_aref, pos_imp, margin = rows(pos * active), rows(pos), rows(con.includemargin)
    k, b, imp = jax.vmap(lambda sr, si, p: constraint._kbi(m, sr, si, p))(rows(con.solref), rows(con.solimp), pos_imp)
    r = jnp.maximum(rows(invweight) * (1 - imp) / imp, mujoco.mjMINVAL)
    aref = -b * jv.reshape(-1) - k * imp * pos_aref
    return d.tree_replace({
        "_impl.efc_J": jac.reshape(4 * n_con, 6 * n_body),
        "_impl.efc_D": 1 / r,
        "_impl.efc_aref": aref,
        "_impl.efc_pos": pos_aref + margin,
        "_impl.efc_margin": margin,
        "_impl.efc_frictionloss": jnp.zeros_like(margin),
    })


def _fwd_position(m, d, plan: BlockPlan):
    """``mjx.fwd_position`` without ``factor_m``: the mass matrix is factorised block by block
    where it is used (``_fwd_acceleration``), so ``qLD`` is not computed. Nothing reads it: the
    Newton solver forms its own Hessian, and ``mjx.euler`` factorises its own matrix when it
    needs one (implicit damping). The contact rows come from ``contact_constraint`` where the
    plan lists the contacts' bodies."""
    with jax.named_scope("fwd_position"):
        d = smooth.kinematics(m, d)
        d = smooth.com_pos(m, d)
        d = smooth.camlight(m, d)
        d = smooth.tendon(m, d)
        d = smooth.crb(m, d)
        d = smooth.tendon_armature(m, d)
        d = collision_driver.collision(m, d)
        if plan.contact_bodies is None:
            d = constraint.make_constraint(m, d)
        else:
            with jax.named_scope("make_constraint"):
                d = contact_constraint(m, d, plan)
        return smooth.transmission(m, d)


def _fwd_acceleration(m, d, plan: BlockPlan):
    """``mjx.fwd_acceleration`` with ``M^-1`` applied body block by body block."""
    with jax.named_scope("fwd_acceleration"):
        qfrc_applied = d.qfrc_applied + support.xfrc_accumulate(m, d)
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + qfrc_applied
        nb = plan.hub // 6 + plan.num_leaves
        qacc_smooth = _small_cholesky_solve(_mass_blocks(m, d, nb), qfrc_smooth.reshape(nb, 6, 1))
        return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=qacc_smooth.reshape(-1))


def forward(m, d, plan: BlockPlan | None):
    """``mjx.forward`` (JAX implementation); with a plan, the mass matrix and the Newton Hessian
    are factorised by body blocks."""
    if plan is None:
        return mjx.forward(m, d)
    with jax.named_scope("forward"):
        d = _fwd_position(m, d, plan)
        d = sensor.sensor_pos(m, d)
        d = mjx.fwd_velocity(m, d)
        d = sensor.sensor_vel(m, d)
        d = mjx.fwd_actuation(m, d)
        d = _fwd_acceleration(m, d, plan)
        if d._impl.efc_J.size == 0:
            return d.replace(qacc=d.qacc_smooth)
        with jax.named_scope("solve"):
            d = solve(m, d, plan)
        return sensor.sensor_acc(m, d)
