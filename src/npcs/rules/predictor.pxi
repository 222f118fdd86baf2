# The predictor and the LQR over the horizon: from a measured state to a window of inputs.
#
# Given the state y measured at tick m and the tick a at which the new packet is predicted to
# arrive, per axis:
#   * with the predictor and use_old_control: run the model from y through ticks m .. a-1 with
#     the inputs already sent for them (planned), then close the loop u[j] = -K (x_hat[j] - r[j])
#     from a on;
#   * with the predictor but without use_old_control: close the loop from m on;
#   * without the predictor, the paper's reading: take y as the state at a and close the loop
#     from there; the plain delayed LQR (delayed_lqr): every value of the window -K (y - r[m]).
# The window [s, s + M) of those inputs is the packet's payload. The model step is one RK4 step
# of x' = f(x, u, theta_hat), bias included (integrator), or the ZOH-discretised linear model
# Phi x + Gamma u without the bias. npcs.control.predictor.plan_plain is the readable numpy
# form this is tested against.


cdef inline void zoh_coefficients(double theta2, double dt, double* p12, double* p22, double* g1, double* g2) noexcept:
    """Exact ZOH of x1' = x2, x2' = theta2 x2 + w (Taylor series near theta2 = 0)."""
    cdef double z = theta2 * dt
    cdef double em1
    if fabs(z) < 1e-2:
        g2[0] = dt * (1 + z * (1 / 2.0 + z * (1 / 6.0 + z * (1 / 24.0 + z * (1 / 120.0 + z / 720.0)))))
        g1[0] = dt * dt * (1 / 2.0 + z * (1 / 6.0 + z * (1 / 24.0 + z * (1 / 120.0 + z * (1 / 720.0 + z / 5040.0)))))
    else:
        em1 = expm1(z)
        g2[0] = em1 / theta2
        g1[0] = (em1 - z) / (theta2 * theta2)
    p12[0] = g2[0]
    p22[0] = exp(z)


cdef struct PlanFlags:
    bint integrator
    bint use_predictor
    bint use_old_control
    bint delayed_lqr


cdef enum:
    REF_POS = 0
    REF_VEL = 1
    REF_ACC = 2

cdef double THETA1_MIN = 0.1  # the feedforward's floor on the estimated theta1 (control/tracking.py)


# The closed loop's law on one axis: the paper's u = -K (x - r), or the servo.
cdef struct Law:
    double k1, k2, k3, limit
    bint servo


cdef inline double law_input(Law* L, double x1, double x2, double z, double* r, double t1, double t2, double t3) noexcept nogil:
    """The input for state (x1, x2), integral z and reference row r (position, velocity,
    acceleration). Paper: ``-(k1 (x1 - r) + k2 (x2 - r'))``, unclamped (the plant clamps).
    Servo: ``(r'' - t2 r' - t3) / max(t1, 0.1) - (k1 (x1 - r) + k2 (x2 - r') + k3 z)``, clamped
    at the acceleration limit."""
    cdef double u, tt
    if not L.servo:
        return -(L.k1 * (x1 - r[REF_POS]) + L.k2 * (x2 - r[REF_VEL]))
    tt = t1 if t1 >= THETA1_MIN else THETA1_MIN
    u = (r[REF_ACC] - t2 * r[REF_VEL] - t3) / tt - (
        L.k1 * (x1 - r[REF_POS]) + L.k2 * (x2 - r[REF_VEL]) + L.k3 * z
    )
    return clamp_limit(u, L.limit)


cdef inline double law_integrate(Law* L, double z, double x1, double u, double r_pos, double dt) noexcept nogil:
    """The integral after one tick, ``z + T (x1 - r)``; anti-windup by conditional integration:
    while ``u`` (as applied) sits at the limit and the new error would drive the law further past
    it, ``z`` stays."""
    cdef double dz = dt * (x1 - r_pos)
    if fabs(u) >= L.limit and -L.k3 * dz * u > 0.0:
        return z
    return z + dz


def servo_input(double x1, double x2, double z, double r_pos, double r_vel, double r_acc,
                theta, gain, double limit):
    """The servo law's input for one axis and tick (the compiled rule; ``theta`` (3,), ``gain``
    (k1, k2, k3)); control/tracking.py's servo_law_plain is its oracle."""
    cdef Law L
    cdef double r[3]
    L.k1, L.k2, L.k3, L.limit, L.servo = float(gain[0]), float(gain[1]), float(gain[2]), limit, True
    r[0], r[1], r[2] = r_pos, r_vel, r_acc
    return law_input(&L, x1, x2, z, r, float(theta[0]), float(theta[1]), float(theta[2]))


def servo_integrate(double z, double x1, double u, double r_pos, gain, double limit, double dt):
    """The servo's integral after one tick (the compiled rule, anti-windup included)."""
    cdef Law L
    L.k1, L.k2, L.k3, L.limit, L.servo = float(gain[0]), float(gain[1]), float(gain[2]), limit, True
    return law_integrate(&L, z, x1, u, r_pos, dt)


cdef inline void model_step(bint integrator, double* x1, double* x2, double u, double t1, double t2, double t3,
                            double dt, double h, double p12, double p22, double g1, double g2) noexcept nogil:
    """The predictor's model over one tick: RK4 of x' = f(x, u, theta), bias included, or the
    ZOH-discretised linear model without the bias."""
    cdef double d1, e1, a2, d2, e2, b2, d3, e3, c2, d4, e4, n1
    if integrator:
        # RK4 on x1' = x2, x2' = t1 u + t2 x2 + t3 (the position stages are the velocities)
        d1 = x2[0]
        e1 = t1 * u + t2 * x2[0] + t3
        a2 = x2[0] + h * e1
        d2 = a2
        e2 = t1 * u + t2 * a2 + t3
        b2 = x2[0] + h * e2
        d3 = b2
        e3 = t1 * u + t2 * b2 + t3
        c2 = x2[0] + dt * e3
        d4 = c2
        e4 = t1 * u + t2 * c2 + t3
        x1[0] = x1[0] + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
        x2[0] = x2[0] + (dt / 6.0) * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
    else:
        n1 = x1[0] + p12 * x2[0] + g1 * u
        x2[0] = p22 * x2[0] + g2 * u
        x1[0] = n1


cdef void plan_axis(
    double y1,
    double y2,
    double z0,
    double t1,
    double t2,
    double t3,
    Law* L,
    double dt,
    PlanFlags f,
    i64 m,
    i64 a,
    i64 s,
    double* planned,
    double* ref,
    i64 ref_base,
    int ref_stride,
    double* out,
    int width,
) noexcept:
    """One axis's window ``out[0 .. width)`` for ticks ``s .. s + width - 1``.

    ``planned[j - m]`` holds the input already sent for tick ``j`` (``m <= j < a``);
    ``ref[(j - ref_base) * ref_stride + c]`` the reference (c = 0 position, 1 velocity, 2
    acceleration); ``z0`` the servo's integral at tick m (carried along the predicted states).
    """
    cdef i64 end = s + width
    cdef double h = 0.5 * dt
    cdef double p12 = 0.0, p22 = 0.0, g1 = 0.0, g2 = 0.0
    cdef double x1, x2, u, u0, z = z0
    cdef i64 j, first, start_closed
    cdef double* r
    if not f.integrator:
        zoh_coefficients(t2, dt, &p12, &p22, &g1, &g2)
        g1 *= t1
        g2 *= t1
    if f.use_predictor:
        x1 = y1
        x2 = y2
        first = m
        start_closed = a if f.use_old_control else m
    elif f.delayed_lqr:
        r = ref + (m - ref_base) * ref_stride
        u0 = law_input(L, y1, y2, z, r, t1, t2, t3)
        for j in range(width):
            out[j] = u0
        return
    else:
        for j in range(s, a):
            if f.use_old_control:
                out[j - s] = planned[j - m]
            else:
                r = ref + (j - ref_base) * ref_stride
                out[j - s] = law_input(L, y1, y2, z, r, t1, t2, t3)
        x1 = y1
        x2 = y2
        first = a
        start_closed = a
    for j in range(first, end):
        r = ref + (j - ref_base) * ref_stride
        if j < start_closed:
            u = planned[j - m]
        else:
            u = law_input(L, x1, x2, z, r, t1, t2, t3)
        if j >= s:
            out[j - s] = u
        if L.servo:
            z = law_integrate(L, z, x1, u, r[REF_POS], dt)
        model_step(f.integrator, &x1, &x2, u, t1, t2, t3, dt, h, p12, p22, g1, g2)


def plan(
    y,
    theta,
    gain,
    double dt,
    bint integrator,
    bint use_predictor,
    bint use_old_control,
    bint delayed_lqr,
    i64 m,
    i64 a,
    i64 s,
    planned,
    ref,
    out,
    *,
    bint servo=False,
    double limit=INFINITY,
    z0=None,
):
    """Fill ``out`` (n_axes, M) with the inputs for ticks ``s .. s+M-1`` (the compiled rule;
    same arguments as :func:`npcs.control.predictor.plan_plain`; with ``servo``, ``gain`` is
    (k1, k2, k3), ``ref`` has the acceleration column and ``z0`` (n_axes,) the integrals)."""
    cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
    cdef double[:, ::1] th = np.ascontiguousarray(theta, dtype=np.float64)
    cdef double[::1] g = np.ascontiguousarray(gain, dtype=np.float64)
    cdef double[:, ::1] pl = np.ascontiguousarray(planned, dtype=np.float64)
    cdef double[:, :, ::1] rf = np.ascontiguousarray(ref, dtype=np.float64)
    cdef double[::1] zv = np.zeros(yv.shape[0]) if z0 is None else np.ascontiguousarray(z0, dtype=np.float64)
    cdef double[:, ::1] ov = out
    cdef PlanFlags f
    cdef Law L
    cdef int ax
    cdef double dummy = 0.0
    if servo and (g.shape[0] < 3 or rf.shape[2] < 3):
        raise ValueError("the servo needs a gain (k1, k2, k3) and the reference's acceleration")
    f.integrator = integrator
    f.use_predictor = use_predictor
    f.use_old_control = use_old_control
    f.delayed_lqr = delayed_lqr
    L.k1 = g[0]
    L.k2 = g[1]
    L.k3 = g[2] if servo else 0.0
    L.limit = limit
    L.servo = servo
    for ax in range(ov.shape[0]):
        plan_axis(
            yv[ax, 0], yv[ax, 1], zv[ax], th[ax, 0], th[ax, 1], th[ax, 2], &L, dt, f, m, a, s,
            &pl[ax, 0] if pl.shape[1] > 0 else &dummy,
            &rf[ax, 0, 0], 0, rf.shape[2], &ov[ax, 0], ov.shape[1],
        )
