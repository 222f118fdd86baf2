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


cdef void plan_axis(
    double y1,
    double y2,
    double t1,
    double t2,
    double t3,
    double k1,
    double k2,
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
    ``ref[(j - ref_base) * ref_stride + c]`` the reference (c = 0 position, 1 velocity).
    """
    cdef i64 end = s + width
    cdef double h = 0.5 * dt
    cdef double p12, p22, g1, g2
    cdef double x1, x2, u, u0
    cdef double d1, e1, a2, d2, e2, b2, d3, e3, c2, d4, e4, n1
    cdef i64 j, first, start_closed
    cdef double* r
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
        u0 = -(k1 * (y1 - r[0]) + k2 * (y2 - r[1]))
        for j in range(width):
            out[j] = u0
        return
    else:
        for j in range(s, a):
            if f.use_old_control:
                out[j - s] = planned[j - m]
            else:
                r = ref + (j - ref_base) * ref_stride
                out[j - s] = -(k1 * (y1 - r[0]) + k2 * (y2 - r[1]))
        x1 = y1
        x2 = y2
        first = a
        start_closed = a
    for j in range(first, end):
        if j < start_closed:
            u = planned[j - m]
        else:
            r = ref + (j - ref_base) * ref_stride
            u = -(k1 * (x1 - r[0]) + k2 * (x2 - r[1]))
        if j >= s:
            out[j - s] = u
        if f.integrator:
            # RK4 on x1' = x2, x2' = t1 u + t2 x2 + t3 (the position stages are the velocities)
            d1 = x2
            e1 = t1 * u + t2 * x2 + t3
            a2 = x2 + h * e1
            d2 = a2
            e2 = t1 * u + t2 * a2 + t3
            b2 = x2 + h * e2
            d3 = b2
            e3 = t1 * u + t2 * b2 + t3
            c2 = x2 + dt * e3
            d4 = c2
            e4 = t1 * u + t2 * c2 + t3
            x1 = x1 + (dt / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
            x2 = x2 + (dt / 6.0) * (e1 + 2.0 * e2 + 2.0 * e3 + e4)
        else:
            n1 = x1 + p12 * x2 + g1 * u
            x2 = p22 * x2 + g2 * u
            x1 = n1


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
):
    """Fill ``out`` (n_axes, M) with the inputs for ticks ``s .. s+M-1`` (the compiled rule;
    same arguments as :func:`npcs.control.predictor.plan_plain`)."""
    cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
    cdef double[:, ::1] th = np.ascontiguousarray(theta, dtype=np.float64)
    cdef double[::1] g = np.ascontiguousarray(gain, dtype=np.float64)
    cdef double[:, ::1] pl = np.ascontiguousarray(planned, dtype=np.float64)
    cdef double[:, :, ::1] rf = np.ascontiguousarray(ref, dtype=np.float64)
    cdef double[:, ::1] ov = out
    cdef PlanFlags f
    cdef int ax
    cdef double dummy = 0.0
    f.integrator = integrator
    f.use_predictor = use_predictor
    f.use_old_control = use_old_control
    f.delayed_lqr = delayed_lqr
    for ax in range(ov.shape[0]):
        plan_axis(
            yv[ax, 0], yv[ax, 1], th[ax, 0], th[ax, 1], th[ax, 2], g[0], g[1], dt, f, m, a, s,
            &pl[ax, 0] if pl.shape[1] > 0 else &dummy,
            &rf[ax, 0, 0], 0, rf.shape[2], &ov[ax, 0], ov.shape[1],
        )
