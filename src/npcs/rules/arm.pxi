# The compiled offline loop of the simulated arm: the axis loop's tick (npcs.sim.objects has
# the same order) with the arm and its ideal twin in place of the two double integrators.
#
# Sending, delivering and offering are the axis loop's own functions (send_state,
# deliver_due, tail_columns); each arm's tick is the arm's compiled step of
# npcs.plants.kernels (arm_step, MuJoCo's C functions inside), called through the address of
# its C entry point on the arrays the arm objects hold: nothing is copied, and the arm objects
# read their counters from the same arrays after the run.

ctypedef void (*arm_step_fn)(
    i64*, double*, double*, double*, double*, double*, double*, double*, double*, double*, double*,
    i64*, double*,
) noexcept


cdef class ArmArrays:
    """One arm's arrays, as :class:`npcs.plants.ur.URArm` holds them (MuJoCo's views of its
    ``mjData`` and the compiled step's own state); see :func:`npcs.plants.kernels.arm_step`."""

    cdef i64[::1] ip, counts
    cdef double[::1] par, qpos, qvel, bias, ctrl, xpos, xmat, st

    def __init__(self, ip, par, qpos, qvel, bias, ctrl, xpos, xmat, st, counts):
        self.ip = ip
        self.par = par
        self.qpos = qpos
        self.qvel = qvel
        self.bias = bias
        self.ctrl = ctrl
        self.xpos = xpos
        self.xmat = xmat
        self.st = st
        self.counts = counts


cdef class ArmEngine(AxisEngine):
    """One offline run of the arm (3 Cartesian axes), advanced by :meth:`run_arm_chunk`.

    ``noise`` (n, 3, 2) and ``theta`` (n, 3) are the arms' shared tables, ``torque_limit``
    their joints' limits; ``st_x``, ``st_applied`` and ``braking`` the offsets of the TCP
    state and the applied input in an arm's state array and of its braking flag in its
    counts; ``step_address`` the address of the arm's compiled step.
    """

    cdef ArmArrays arm, twin
    cdef double[:, :, ::1] noise
    cdef double[:, ::1] theta
    cdef double[::1] torque_limit
    cdef arm_step_fn step_fn
    cdef int st_x, st_applied, braking

    def __init__(self, *args, ArmArrays arm, ArmArrays twin, noise, theta, torque_limit,
                 size_t step_address, int st_x, int st_applied, int braking, **kwargs):
        super().__init__(*args, n_axes=3, **kwargs)
        self.arm = arm
        self.twin = twin
        self.noise = np.ascontiguousarray(noise, dtype=np.float64)
        self.theta = np.ascontiguousarray(theta, dtype=np.float64)
        self.torque_limit = np.ascontiguousarray(torque_limit, dtype=np.float64)
        if self.noise.shape[1] != 3 or self.noise.shape[2] != 2 or self.theta.shape[1] != 3:
            raise ValueError("the arm's tables must be noise (n, 3, 2) and theta (n, 3)")
        if step_address == 0:
            raise ValueError("the arm's compiled step has no address")
        for a in (arm, twin):
            if (a.qpos.shape[0] < 6 or a.qvel.shape[0] < 6 or a.bias.shape[0] < 6 or a.ctrl.shape[0] < 6
                    or a.xpos.shape[0] < 3 or a.xmat.shape[0] < 9 or self.torque_limit.shape[0] < 6):
                raise ValueError("the arm's arrays are not those of a 6-joint arm")
            if not (0 <= st_x <= a.st.shape[0] - 6 and 0 <= st_applied <= a.st.shape[0] - 3
                    and 0 <= braking < a.counts.shape[0]):
                raise ValueError("the arm's state offsets lie outside its arrays")
        self.step_fn = <arm_step_fn>step_address
        self.st_x = st_x
        self.st_applied = st_applied
        self.braking = braking

    def run_chunk(self, *args):
        """Not for the arm: its ticks run with :meth:`run_arm_chunk`."""
        raise TypeError("ArmEngine runs its ticks with run_arm_chunk(k0, k1, rows)")

    def run_arm_chunk(self, i64 k0, i64 k1, rows):
        """Run ticks ``k0 .. k1 - 1``; one trace row per tick into ``rows``. Returns the
        number of ticks run (fewer when the run diverged)."""
        cdef double[:, ::1] rv = rows
        cdef i64 k
        if k1 - k0 > rv.shape[0] or k1 > self.noise.shape[0] or k1 > self.theta.shape[0]:
            raise ValueError("a chunk's tables are shorter than the chunk")
        for k in range(k0, k1):
            arm_tick(self, k, &rv[k - k0, 0])
            self.ticks_run = k + 1
            if self.diverged:
                break
        return self.ticks_run - k0


cdef inline void arm_step_call(ArmEngine e, ArmArrays a, double* u, i64 k) noexcept:
    e.step_fn(
        &a.ip[0], &a.par[0], u, &e.theta[k, 0], &a.qpos[0], &a.qvel[0], &a.bias[0], &a.ctrl[0],
        &a.xpos[0], &a.xmat[0], &a.st[0], &a.counts[0], &e.torque_limit[0],
    )


cdef int arm_tick(ArmEngine e, i64 k, double* row) except -1:
    cdef double t = k * e.dt
    cdef double y[6]
    cdef double yi[6]
    cdef double x[6]
    cdef double xi[6]
    cdef double vel[3]
    cdef double u[3]
    cdef double ui[3]
    cdef double fb_delay
    cdef double* sx = &e.arm.st[e.st_x]
    cdef double* si = &e.twin.st[e.st_x]
    cdef int ax, i, q
    cdef bint diverged = False
    # 1. sample and send the state: the TCP's position and velocity per axis, with noise
    for i in range(6):
        x[i] = sx[i]
        xi[i] = si[i]
        y[i] = x[i] + e.noise[k, i // 2, i % 2]
        yi[i] = xi[i] + e.noise[k, i // 2, i % 2]
    fb_delay = send_state(e, k, t, y)
    # 2. everything that arrives by now, 3. apply
    deliver_due(e, k, t)
    for ax in range(3):
        vel[ax] = y[2 * ax + 1]
    comp_input(e.comp, k, vel)
    for ax in range(3):
        u[ax] = e.comp.uv[ax]
    # the ideal twin, on the same noise
    e.ideal.compute(k, yi, 2, e.ref, ui)
    e.ref.ensure(k, k + 1)
    # the trace row: time, then 15 quantities, each for the 3 axes (npcs.metrics.trace_columns)
    row[0] = t
    for ax in range(3):
        row[1 + ax] = x[2 * ax]
        row[4 + ax] = x[2 * ax + 1]
        row[7 + ax] = xi[2 * ax]
        row[10 + ax] = xi[2 * ax + 1]
        row[13 + ax] = y[2 * ax]
        row[16 + ax] = y[2 * ax + 1]
        row[19 + ax] = e.ref.tv[ax, k - e.ref.base, 0]
        row[22 + ax] = u[ax]
        row[25 + ax] = ui[ax]
        for q in range(3):
            row[28 + 3 * q + ax] = e.theta[k, q]
            row[37 + 3 * q + ax] = e.ctrl.th[ax, q]
        if not fabs(x[2 * ax] - xi[2 * ax]) <= e.divergence:  # NaN counts as diverged
            diverged = True
    tail_columns(e, fb_delay, &row[46])
    metrics_add(e.metrics, row)
    # step both arms; the arm may brake instead of u, and reports what it applied
    arm_step_call(e, e.arm, u, k)
    arm_step_call(e, e.twin, ui, k)
    plant_applied(e.side, e.comp, y, 2, &e.arm.st[e.st_applied], e.arm.counts[e.braking] != 0)
    e.ideal.applied(yi, 2, ui)
    if diverged:
        e.diverged = True
    return 0
