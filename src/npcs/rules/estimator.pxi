# Online parameter estimator: recursive least squares with one forgetting factor, per axis.
#
# The paper's regression, on the samples a state packet reports:
#     (y2[k] - y2[k-1]) / T = theta1 u[k-1] + theta2 y2[k-1] + theta3
# Beyond the paper, baseline_ticks = n > 1 regresses over n ticks, with the velocity mean
# taken by the trapezoidal rule over the span (the trapezoid's end weights cancel the noise
# the one-tick regressor shares with its target); see npcs.control.estimator.

cdef enum:
    HISTORY = 4096
    HISTORY_MASK = 4095


cdef void rls_update(double* theta, double* p, double phi0, double phi1, double phi2, double z, double lam) noexcept:
    """One RLS step in place: ``theta`` (3,), ``p`` (3, 3) row-major."""
    cdef double pphi0 = p[0] * phi0 + p[1] * phi1 + p[2] * phi2
    cdef double pphi1 = p[3] * phi0 + p[4] * phi1 + p[5] * phi2
    cdef double pphi2 = p[6] * phi0 + p[7] * phi1 + p[8] * phi2
    cdef double den = lam + (phi0 * pphi0 + phi1 * pphi1 + phi2 * pphi2)
    cdef double g0 = pphi0 / den
    cdef double g1 = pphi1 / den
    cdef double g2 = pphi2 / den
    cdef double err = z - (phi0 * theta[0] + phi1 * theta[1] + phi2 * theta[2])
    cdef double g[3]
    cdef double pp[3]
    cdef int i, j
    cdef double s
    theta[0] += g0 * err
    theta[1] += g1 * err
    theta[2] += g2 * err
    g[0] = g0
    g[1] = g1
    g[2] = g2
    pp[0] = pphi0
    pp[1] = pphi1
    pp[2] = pphi2
    for i in range(3):
        for j in range(3):
            p[3 * i + j] = (p[3 * i + j] - g[i] * pp[j]) / lam
    for i in range(3):
        for j in range(i + 1, 3):
            s = 0.5 * (p[3 * i + j] + p[3 * j + i])
            p[3 * i + j] = s
            p[3 * j + i] = s


cdef class EstimatorCore:
    """Per-axis RLS estimates of theta and the history of received samples."""

    cdef public int n_axes, baseline
    cdef public double lam, dt
    cdef public object theta, p
    cdef double[:, ::1] th
    cdef double[:, :, ::1] pm
    cdef double[:, ::1] hy
    cdef double[:, ::1] hu
    cdef i64[::1] hyt
    cdef i64[::1] hut
    cdef public i64 newest, n_updates

    def __init__(self, int n_axes, *, double forgetting_factor, double p0=1.0, double time_step=0.008, int baseline_ticks=1):
        self.n_axes = n_axes
        self.lam = forgetting_factor
        self.dt = time_step
        self.baseline = baseline_ticks
        self.theta = np.tile(np.array([1.0, 0.0, 0.0]), (n_axes, 1))
        self.p = np.tile(np.eye(3) * p0, (n_axes, 1, 1))
        self.th = self.theta
        self.pm = self.p
        self.hy = np.zeros((n_axes, HISTORY))
        self.hu = np.zeros((n_axes, HISTORY))
        self.hyt = np.full(HISTORY, -1, dtype=np.int64)
        self.hut = np.full(HISTORY, -1, dtype=np.int64)
        self.newest = -1
        self.n_updates = 0

    def observe(self, i64 tick, samples):
        """Feed what one state packet reports (samples: (n_axes, 4), see StatePacket)."""
        cdef double[:, ::1] s = np.ascontiguousarray(samples, dtype=np.float64)
        est_observe(self, tick, s)

    def update(self, double u_prev, double y2_prev, double y2, double time_step, int axis=0):
        """Feed one one-tick sample; non-finite samples are ignored."""
        est_update_one(self, axis, u_prev, y2_prev, y2, time_step)


cdef void est_update_one(EstimatorCore e, int ax, double u_prev, double y2_prev, double y2, double dt) noexcept:
    cdef double z = (y2 - y2_prev) / dt
    if not (isfinite(z) and isfinite(u_prev) and isfinite(y2_prev)):
        return
    rls_update(&e.th[ax, 0], &e.pm[ax, 0, 0], u_prev, y2_prev, 1.0, z, e.lam)
    e.n_updates += 1


cdef bint baseline_sample(EstimatorCore e, int ax, i64 m, double* ubar, double* ybar, double* z) noexcept:
    """One long-baseline regression sample ending at tick ``m``.

    The span starts at the latest tick at or before ``m - n`` with a velocity (looking back at
    most ``n`` more ticks) and needs inputs for at least half of its ticks.
    """
    cdef i64 n = e.baseline
    cdef i64 s0 = -1
    cdef i64 k, t_prev, span, cnt
    cdef double area, y_prev, yk, su
    if e.hyt[m & HISTORY_MASK] != m:
        return False
    k = m - n
    while k > m - 2 * n - 1:
        if k < 0:
            break
        if e.hyt[k & HISTORY_MASK] == k:
            s0 = k
            break
        k -= 1
    if s0 < 0:
        return False
    area = 0.0
    t_prev = s0
    y_prev = e.hy[ax, s0 & HISTORY_MASK]
    for k in range(s0 + 1, m + 1):
        if e.hyt[k & HISTORY_MASK] == k:
            yk = e.hy[ax, k & HISTORY_MASK]
            area += 0.5 * (y_prev + yk) * (k - t_prev)
            t_prev = k
            y_prev = yk
    span = m - s0
    su = 0.0
    cnt = 0
    for k in range(s0, m):
        if e.hut[k & HISTORY_MASK] == k:
            su += e.hu[ax, k & HISTORY_MASK]
            cnt += 1
    if 2 * cnt < span:
        return False
    z[0] = (e.hy[ax, m & HISTORY_MASK] - e.hy[ax, s0 & HISTORY_MASK]) / (span * e.dt)
    ubar[0] = su / cnt
    ybar[0] = area / span
    return True


cdef void est_observe(EstimatorCore e, i64 tick, double[:, ::1] samples) noexcept:
    """Every state packet carries one regression sample per axis (columns y1, y2, y2_prev, u_prev)."""
    cdef int ax
    cdef double ubar, ybar, z
    cdef i64 i, j
    if e.baseline <= 1:
        if tick >= 1:
            for ax in range(e.n_axes):
                est_update_one(e, ax, samples[ax, 3], samples[ax, 2], samples[ax, 1], e.dt)
        return
    for ax in range(e.n_axes):
        i = tick & HISTORY_MASK
        e.hy[ax, i] = samples[ax, 1]
        e.hyt[i] = tick
        if tick >= 1:
            j = (tick - 1) & HISTORY_MASK
            e.hu[ax, j] = samples[ax, 3]
            e.hut[j] = tick - 1
    if tick <= e.newest:
        return
    e.newest = tick
    for ax in range(e.n_axes):
        if baseline_sample(e, ax, tick, &ubar, &ybar, &z):
            rls_update(&e.th[ax, 0], &e.pm[ax, 0, 0], ubar, ybar, 1.0, z, e.lam)
            e.n_updates += 1


def rls_step(theta, p, phi, double z, double lam):
    """One RLS step in place on ``theta`` (3,) and ``p`` (3, 3) C-contiguous float64 arrays
    with the regressor ``phi`` (3,) (the compiled rule, for tests against the numpy form)."""
    cdef double[::1] th = theta
    cdef double[:, ::1] pm = p
    cdef double[::1] ph = np.ascontiguousarray(phi, dtype=np.float64)
    rls_update(&th[0], &pm[0, 0], ph[0], ph[1], ph[2], z, lam)
