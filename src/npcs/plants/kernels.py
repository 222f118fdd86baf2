"""The arm's compiled code, all of it in this one file: the limit check, the servo, the tick.

numba caches a compiled function keyed on the file that defines it; a kernel that called
compiled functions or read constants of another file would run stale after an edit there.
So every function compiled for the arm, and every constant they read, is here: an edit of
any of them recompiles them all. (Nothing here imports MuJoCo at import time, so the real
robot's adapter uses the limit check without the simulator installed.)

The arm's tick calls MuJoCo's C functions directly (:func:`c_call`): through the Python
bindings every call costs more than the arithmetic it starts, and a tick runs several MuJoCo
steps of a handful of calls each. The functions are those of the library the bindings loaded
(``libmujoco`` in the ``mujoco`` package), called with the addresses of the bindings' own
``mjModel`` and ``mjData``; the arrays the compiled code reads and writes are the bindings'
views of ``mjData``, so nothing is copied. The address of a C function is an ordinary
argument, so the compiled code is cached across processes (numba's own ctypes support bakes
the address into the code, which cannot be cached).
"""

from __future__ import annotations

import ctypes
import math
from functools import cache
from pathlib import Path
from typing import Any, cast

import numpy as np
from llvmlite import ir
from numba import carray, cfunc, njit, types
from numba.extending import intrinsic
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

REFUSE_WORKSPACE = 1
"""Refusal reason bit: the stopping point would leave the workspace."""
REFUSE_JOINT = 2
"""Refusal reason bit: the stopping configuration would leave a joint range."""
REFUSE_SPEED = 4
"""Refusal reason bit: a TCP or joint speed limit would be exceeded (or the command is not finite)."""


# --------------------------------------------------------------------------- MuJoCo's C functions

MJ_FUNCTIONS = ("mj_step1", "mj_step2", "mj_jacSite", "mj_jacDot", "mj_mulM")
"""The C functions the arm's tick calls, in the order of :func:`mj_functions`'s table."""
STEP1, STEP2, JAC_SITE, JAC_DOT, MUL_M = range(len(MJ_FUNCTIONS))


def _library_path() -> Path:
    import mujoco

    here = Path(mujoco.__file__).resolve().parent
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        found = sorted(p for p in here.glob(pattern) if "_" not in p.name)
        if found:
            return found[0]
    raise ImportError(f"plant.kind=ur5: MuJoCo's C library is not in {here} (reinstall mujoco)")


@cache
def mj_functions() -> np.ndarray:
    """The addresses of :data:`MJ_FUNCTIONS` in the loaded MuJoCo library, shape (5,), uint64."""
    lib = ctypes.CDLL(str(_library_path()))
    return np.array(
        [ctypes.cast(getattr(lib, name), ctypes.c_void_p).value for name in MJ_FUNCTIONS], dtype=np.uint64
    )


def _llvm_type(t: Any) -> ir.Type:
    if t == types.uint64:
        return ir.IntType(8).as_pointer()  # an address: a pointer argument
    if t == types.int32:
        return ir.IntType(32)  # a C int
    raise TypeError(f"c_call: arguments are addresses (uint64) or C ints (int32), not {t}")


def _c_call(typingctx: Any, address: Any, args: Any) -> Any:  # pragma: no cover - compiled
    """``c_call(address, (a, b, ...))``: call the C function ``void f(...)`` at ``address``.

    Each argument is an address (``uint64``, passed as a pointer) or a C ``int`` (``int32``).
    """
    if not isinstance(address, types.Integer) or not isinstance(args, types.BaseTuple):
        return None
    arg_types = [_llvm_type(t) for t in cast(Any, args).types]
    sig = types.void(address, args)

    def codegen(context: Any, builder: Any, signature: Any, llargs: Any) -> Any:
        fnty = ir.FunctionType(ir.VoidType(), arg_types)
        fn = builder.inttoptr(llargs[0], fnty.as_pointer())
        values = []
        for i, t in enumerate(arg_types):
            v = builder.extract_value(llargs[1], i)
            values.append(builder.inttoptr(v, t) if isinstance(t, ir.PointerType) else v)
        builder.call(fn, values)
        return context.get_dummy_value()

    return sig, codegen


c_call: Any = intrinsic(_c_call)


# --------------------------------------------------------------------------- the arm's arrays

SINGULAR_EPS = 0.02
"""Below this smallest singular value of the Jacobian [m or 1] the servo damps its inverse."""
SINGULAR_DAMPING = 0.01
"""Largest damping of the inverse (reached at the singularity)."""

COUNT_NAMES = (
    "refused_ticks",
    "refused_workspace",
    "refused_joint",
    "refused_speed",
    "plant_brake_trips",
    "torque_limited_steps",
    "singular_ticks",
    "windup_ticks",
)
"""The arm's counters, in the order of its count array (whose last entry is the braking flag)."""
BRAKING = len(COUNT_NAMES)
N_COUNTS = BRAKING + 1

# the arm's state array: Jacobian (6 x 6), TCP position and velocity (3 x 2), v_cmd, applied
ST_JAC, ST_X, ST_VCMD, ST_APPLIED, ST_SIZE = 0, 36, 42, 45, 48
# the integer table: MuJoCo's functions (see MJ_FUNCTIONS), model, data, substeps, site, body
IP_MODEL, IP_DATA, IP_SUBSTEPS, IP_SITE, IP_BODY, IP_SIZE = 5, 6, 7, 8, 9, 10
# the parameter array: servo gains and step, windup, singularity, limits, held rotation
P_KV, P_KP, P_KD, P_H, P_WINDUP, P_EPS, P_DAMPING = range(7)
P_REACH, P_VMAX, P_DECEL, P_DT = range(7, 11)
P_LOWER, P_UPPER, P_SHOULDER = 11, 14, 17
P_QLOWER, P_QUPPER, P_QDMAX, P_ROT, P_SIZE = 20, 26, 32, 38, 47


# --------------------------------------------------------------------------- the limit check


@njit(cache=True, nogil=True)
def _violation(
    p: FloatArray, lower: FloatArray, upper: FloatArray, shoulder: FloatArray, reach: float
) -> float:
    g = 0.0
    r2 = 0.0
    for i in range(3):
        g = max(g, lower[i] - p[i], p[i] - upper[i])
        r2 += (p[i] - shoulder[i]) ** 2
    return max(g, math.sqrt(r2) - reach)


@njit(cache=True, nogil=True)
def check_kernel(
    p: FloatArray,
    v: FloatArray,
    a: FloatArray,
    q: FloatArray,
    qd: FloatArray,
    jac: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    shoulder: FloatArray,
    reach: float,
    q_lower: FloatArray,
    q_upper: FloatArray,
    qd_max: FloatArray,
    v_max: float,
    decel: float,
    dt: float,
) -> int:  # pragma: no cover - compiled; tested through URLimits.check
    reason = 0
    v1 = np.empty(3)
    p1 = np.empty(3)
    stop = np.empty(3)
    speed0 = 0.0
    speed1 = 0.0
    for i in range(3):
        v1[i] = v[i] + a[i] * dt
        p1[i] = p[i] + (v[i] + 0.5 * a[i] * dt) * dt
        speed0 += v[i] * v[i]
        speed1 += v1[i] * v1[i]
    speed0 = math.sqrt(speed0)
    speed1 = math.sqrt(speed1)
    run = speed1 / (2.0 * decel) + dt
    for i in range(3):
        stop[i] = p1[i] + v1[i] * run
    g_stop = _violation(stop, lower, upper, shoulder, reach)
    g_now = _violation(p, lower, upper, shoulder, reach)
    if g_stop > 0.0 and g_stop > max(g_now, 0.0) + 1e-12:
        reason |= REFUSE_WORKSPACE
    if speed1 > v_max and speed1 > speed0:
        reason |= REFUSE_SPEED
    # joint speeds after the tick and joint motion of the braking path, through J^-1
    mat = np.empty((6, 6))
    rhs = np.zeros(6)
    qd1 = np.empty(6)
    dq_stop = np.empty(6)
    for i in range(6):
        for j in range(6):
            mat[i, j] = jac[i, j]
    for i in range(3):
        rhs[i] = v1[i]
    solve_linear(mat, rhs, qd1)
    for i in range(6):
        rhs[i] = stop[i] - p1[i] if i < 3 else 0.0
        for j in range(6):
            mat[i, j] = jac[i, j]
    solve_linear(mat, rhs, dq_stop)
    for j in range(6):
        q_stop = q[j] + 0.5 * (qd[j] + qd1[j]) * dt + dq_stop[j]
        e_stop = max(q_lower[j] - q_stop, q_stop - q_upper[j], 0.0)
        e_now = max(q_lower[j] - q[j], q[j] - q_upper[j], 0.0)
        if e_stop > 0.0 and e_stop > e_now + 1e-12:
            reason |= REFUSE_JOINT
        if abs(qd1[j]) > qd_max[j] and abs(qd1[j]) > abs(qd[j]):
            reason |= REFUSE_SPEED
    return reason


@njit(cache=True, nogil=True)
def solve_linear(mat: FloatArray, rhs: FloatArray, out: FloatArray) -> None:  # pragma: no cover
    """Solve ``mat x = rhs`` into ``out`` by Gaussian elimination with partial pivoting.

    For the small (6 x 6) systems of the servo and the limit check, compiled without LAPACK
    (which is slow to compile); ``mat`` and ``rhs`` are overwritten.
    """
    n = mat.shape[0]
    for c in range(n):
        piv = c
        big = abs(mat[c, c])
        for r in range(c + 1, n):
            if abs(mat[r, c]) > big:
                big = abs(mat[r, c])
                piv = r
        if piv != c:
            for j in range(n):
                tmp = mat[c, j]
                mat[c, j] = mat[piv, j]
                mat[piv, j] = tmp
            tmp = rhs[c]
            rhs[c] = rhs[piv]
            rhs[piv] = tmp
        for r in range(c + 1, n):
            f = mat[r, c] / mat[c, c]
            for j in range(c, n):
                mat[r, j] -= f * mat[c, j]
            rhs[r] -= f * rhs[c]
    for r in range(n - 1, -1, -1):
        acc = rhs[r]
        for j in range(r + 1, n):
            acc -= mat[r, j] * out[j]
        out[r] = acc / mat[r, r]


# --------------------------------------------------------------------------- the compiled tick


@njit(cache=True, nogil=True)
def arm_refresh(
    ip: NDArray[np.int64], xpos: FloatArray, qvel: FloatArray, st: FloatArray
) -> None:  # pragma: no cover
    """Position- and velocity-dependent quantities of the current state (``mj_step1``): the
    TCP Jacobian, position and velocity into the state array ``st``."""
    m, d = np.uint64(ip[IP_MODEL]), np.uint64(ip[IP_DATA])
    c_call(ip[STEP1], (m, d))
    jp = np.uint64(st[ST_JAC:].ctypes.data)
    c_call(ip[JAC_SITE], (m, d, jp, np.uint64(jp + 18 * 8), np.int32(ip[IP_SITE])))
    for i in range(3):
        st[ST_X + 2 * i] = xpos[i]
        acc = 0.0
        for j in range(6):
            acc += st[ST_JAC + 6 * i + j] * qvel[j]
        st[ST_X + 2 * i + 1] = acc


@njit(cache=True, nogil=True)
def arm_reason(
    u: FloatArray, th: FloatArray, qpos: FloatArray, qvel: FloatArray, st: FloatArray, par: FloatArray
) -> int:  # pragma: no cover - compiled; tested through the arm's refusals
    """Why command ``u`` must be refused now (bit mask, 0 if it may run); the TCP
    acceleration it demands, ``th[0] u + th[1] v + th[2]``, is written over ``u``."""
    x = st[ST_X : ST_X + 6].reshape(3, 2)
    finite = True
    for i in range(3):
        u[i] = th[0] * u[i] + th[1] * x[i, 1] + th[2]
        finite = finite and math.isfinite(u[i])
    if not finite:
        return REFUSE_SPEED
    return check_kernel(
        x[:, 0].copy(), x[:, 1].copy(), u, qpos, qvel, st[ST_JAC : ST_JAC + 36].reshape(6, 6),
        par[P_LOWER : P_LOWER + 3], par[P_UPPER : P_UPPER + 3], par[P_SHOULDER : P_SHOULDER + 3],
        par[P_REACH], par[P_QLOWER : P_QLOWER + 6], par[P_QUPPER : P_QUPPER + 6],
        par[P_QDMAX : P_QDMAX + 6], par[P_VMAX], par[P_DECEL], par[P_DT],
    )  # fmt: skip


@njit(cache=True, nogil=True)
def arm_step(
    ip: NDArray[np.int64],
    par: FloatArray,
    u: FloatArray,
    th: FloatArray,
    qpos: FloatArray,
    qvel: FloatArray,
    bias: FloatArray,
    ctrl: FloatArray,
    xpos: FloatArray,
    xmat: FloatArray,
    st: FloatArray,
    counts: NDArray[np.int64],
    torque_limit: FloatArray,
) -> None:  # pragma: no cover - compiled; tested through the arm's motion
    """One tick of the arm: check command ``u``, brake instead if it is refused, keep the
    commanded velocity near the actual one, and run the servo over its MuJoCo steps."""
    a = u.copy()
    reason = arm_reason(a, th, qpos, qvel, st, par)
    x = st[ST_X : ST_X + 6].reshape(3, 2)
    v_cmd = st[ST_VCMD : ST_VCMD + 3]
    applied = st[ST_APPLIED : ST_APPLIED + 3]
    if reason:
        counts[0] += 1
        counts[1] += (reason & REFUSE_WORKSPACE) != 0
        counts[2] += (reason & REFUSE_JOINT) != 0
        counts[3] += (reason & REFUSE_SPEED) != 0
        if not counts[BRAKING]:
            counts[4] += 1
            v_cmd[:] = x[:, 1]
        counts[BRAKING] = 1
        # the brake: decelerate v_cmd along its line, ending at exactly zero
        speed = math.sqrt(v_cmd[0] * v_cmd[0] + v_cmd[1] * v_cmd[1] + v_cmd[2] * v_cmd[2])
        f = min(par[P_DECEL], speed / par[P_DT]) / speed if speed != 0.0 else 0.0
        for i in range(3):
            a[i] = -v_cmd[i] * f if speed != 0.0 else 0.0
        applied[:] = a
    else:
        counts[BRAKING] = 0
        applied[:] = u
    # keep the commanded velocity near the actual one (torque limits, friction)
    windup = par[P_WINDUP]
    gap = v_cmd - x[:, 1]
    g = math.sqrt(gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2])
    if g > windup:
        counts[7] += 1
        for i in range(3):
            v_cmd[i] = x[i, 1] + gap[i] * (windup / g)
    # damping of the inverse near a singularity, fixed for the tick
    eps = par[P_EPS]
    smin = singular_value_below(st[ST_JAC : ST_JAC + 36].reshape(6, 6), eps)
    lam2 = 0.0
    if smin < eps:
        counts[6] += 1
        lam2 = (par[P_DAMPING] * (1.0 - (smin / eps) ** 2)) ** 2
    for _ in range(ip[IP_SUBSTEPS]):
        counts[5] += servo_step(ip, par, a, lam2, qvel, bias, ctrl, xpos, xmat, st, torque_limit)


@njit(cache=True, nogil=True)
def servo_step(
    ip: NDArray[np.int64],
    par: FloatArray,
    a: FloatArray,
    lam2: float,
    qvel: FloatArray,
    bias: FloatArray,
    ctrl: FloatArray,
    xpos: FloatArray,
    xmat: FloatArray,
    st: FloatArray,
    torque_limit: FloatArray,
) -> int:  # pragma: no cover - compiled; tested through the arm's motion
    """One MuJoCo step of the on-site servo with commanded TCP acceleration ``a``; 1 if a
    joint torque was clamped to its limit, else 0."""
    m, d = np.uint64(ip[IP_MODEL]), np.uint64(ip[IP_DATA])
    jdot = np.empty((6, 6))
    qdd = np.empty(6)
    tau = np.empty(6)
    point = st[ST_X : ST_X + 6].reshape(3, 2)[:, 0].copy()
    jd = np.uint64(jdot.ctypes.data)
    c_call(
        ip[JAC_DOT], (m, d, jd, np.uint64(jd + 18 * 8), np.uint64(point.ctypes.data), np.int32(ip[IP_BODY]))
    )
    servo_qdd(
        st[ST_JAC : ST_JAC + 36].reshape(6, 6), jdot, qvel, xmat.reshape(3, 3),
        par[P_ROT : P_ROT + 9].reshape(3, 3), a, st[ST_VCMD : ST_VCMD + 3], par[P_KV], par[P_KP],
        par[P_KD], lam2, qdd,
    )  # fmt: skip
    c_call(ip[MUL_M], (m, d, np.uint64(tau.ctypes.data), np.uint64(qdd.ctypes.data)))
    limited = 0
    for i in range(6):
        tau[i] += bias[i]
        if abs(tau[i]) > torque_limit[i]:
            limited = 1
    for i in range(6):
        ctrl[i] = min(max(tau[i], -torque_limit[i]), torque_limit[i]) if limited else tau[i]
    c_call(ip[STEP2], (m, d))
    h = par[P_H]
    for i in range(3):
        st[ST_VCMD + i] += a[i] * h
    arm_refresh(ip, xpos, qvel, st)
    return limited


@njit(cache=True, nogil=True)
def singular_value_below(
    jac: FloatArray, eps: float
) -> float:  # pragma: no cover - compiled; tested against LAPACK
    """The smallest singular value of ``jac`` when it may be below ``eps``, else infinity.

    Far from a singularity (every tick but a few) a Cholesky factorisation of
    ``J^T J - eps^2 I`` succeeds, which proves every singular value above ``eps``; only when
    it fails is the smallest singular value computed.
    """
    n = jac.shape[0]
    g = np.empty((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = 0.0
            for r in range(n):
                acc += jac[r, i] * jac[r, j]
            g[i, j] = acc
        g[i, i] -= eps * eps
    for j in range(n):
        s = g[j, j]
        for k in range(j):
            s -= g[j, k] * g[j, k]
        if s <= 0.0:
            return smallest_singular_value(jac)
        s = math.sqrt(s)
        g[j, j] = s
        for i in range(j + 1, n):
            acc = g[i, j]
            for k in range(j):
                acc -= g[i, k] * g[j, k]
            g[i, j] = acc / s
    return math.inf


@njit(cache=True, nogil=True)
def smallest_singular_value(mat: FloatArray) -> float:  # pragma: no cover - compiled; tested against LAPACK
    """The smallest singular value of a square matrix, by one-sided Jacobi rotations of a copy
    of its columns until they are orthogonal (the singular values are then their norms)."""
    u = mat.copy()
    n = u.shape[1]
    for _sweep in range(60):
        rotated = False
        for i in range(n - 1):
            for j in range(i + 1, n):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for r in range(n):
                    alpha += u[r, i] * u[r, i]
                    beta += u[r, j] * u[r, j]
                    gamma += u[r, i] * u[r, j]
                if abs(gamma) <= 1e-15 * math.sqrt(alpha * beta) or gamma == 0.0:
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for r in range(n):
                    ui = u[r, i]
                    uj = u[r, j]
                    u[r, i] = c * ui - s * uj
                    u[r, j] = s * ui + c * uj
        if not rotated:
            break
    smin = math.inf
    for j in range(n):
        acc = 0.0
        for r in range(n):
            acc += u[r, j] * u[r, j]
        smin = min(smin, math.sqrt(acc))
    return smin


@njit(cache=True, nogil=True)
def servo_qdd(
    jac: FloatArray,
    jdot: FloatArray,
    qvel: FloatArray,
    rot: FloatArray,
    rot_hold: FloatArray,
    a: FloatArray,
    v_cmd: FloatArray,
    kv: float,
    kp: float,
    kd: float,
    lam2: float,
    out: FloatArray,
) -> None:  # pragma: no cover - compiled; its result is tested through the arm's motion
    """Joint accelerations of the servo, written to ``out`` [rad/s^2].

    ``xdd = [a + kv (v_cmd - v); kp e_rot - kd w]`` with ``e_rot`` the rotation vector from
    ``rot`` to ``rot_hold``, and ``out = J^-1 (xdd - Jdot qdot)``; with ``lam2 > 0`` the damped
    least-squares ``(J^T J + lam2 I)^-1 J^T (...)`` instead.
    """
    nu = np.zeros(6)
    bias = np.zeros(6)
    for i in range(6):
        for j in range(6):
            nu[i] += jac[i, j] * qvel[j]
            bias[i] += jdot[i, j] * qvel[j]
    e = np.zeros((3, 3))  # rot_hold rot^T
    for i in range(3):
        for j in range(3):
            for m in range(3):
                e[i, j] += rot_hold[i, m] * rot[j, m]
    vx = 0.5 * (e[2, 1] - e[1, 2])
    vy = 0.5 * (e[0, 2] - e[2, 0])
    vz = 0.5 * (e[1, 0] - e[0, 1])
    sn = math.sqrt(vx * vx + vy * vy + vz * vz)
    cs = 0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0)
    f = math.atan2(sn, cs) / sn if sn > 1e-12 else 1.0
    b = np.empty(6)
    for i in range(3):
        b[i] = a[i] + kv * (v_cmd[i] - nu[i]) - bias[i]
    b[3] = kp * f * vx - kd * nu[3] - bias[3]
    b[4] = kp * f * vy - kd * nu[4] - bias[4]
    b[5] = kp * f * vz - kd * nu[5] - bias[5]
    mat = np.empty((6, 6))
    rhs = np.empty(6)
    if lam2 > 0.0:  # (J^T J + lam2 I) x = J^T b
        for i in range(6):
            rhs[i] = 0.0
            for m in range(6):
                rhs[i] += jac[m, i] * b[m]
            for j in range(6):
                acc = lam2 if i == j else 0.0
                for m in range(6):
                    acc += jac[m, i] * jac[m, j]
                mat[i, j] = acc
    else:
        for i in range(6):
            rhs[i] = b[i]
            for j in range(6):
                mat[i, j] = jac[i, j]
    solve_linear(mat, rhs, out)


# --------------------------------------------------------------------------- the C entry point

_F64, _I64 = types.CPointer(types.float64), types.CPointer(types.int64)
ARM_STEP_SIGNATURE = types.void(_I64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _F64, _I64, _F64)
"""``arm_step``'s arguments as C pointers, in its order (the compiled offline loop calls it)."""


def _arm_step_c(
    ip, par, u, th, qpos, qvel, bias, ctrl, xpos, xmat, st, counts, torque_limit
):  # pragma: no cover - compiled
    arm_step(
        carray(ip, IP_SIZE), carray(par, P_SIZE), carray(u, 3), carray(th, 3), carray(qpos, 6),
        carray(qvel, 6), carray(bias, 6), carray(ctrl, 6), carray(xpos, 3), carray(xmat, 9),
        carray(st, ST_SIZE), carray(counts, N_COUNTS), carray(torque_limit, 6),
    )  # fmt: skip


@cache
def arm_step_entry() -> Any:
    """:func:`arm_step` as a C function (numba ``cfunc``, cached like the rest), for the
    compiled offline loop (:class:`npcs.rules.ArmEngine`): its ``.address`` is what the loop
    calls, with the arrays the arm holds. Compiled on first use, not at import."""
    return cfunc(ARM_STEP_SIGNATURE, cache=True)(_arm_step_c)
