# The control unit at the controller: a state packet in, a window of future inputs out.
#
# In the order of the block diagram: measure the RTT from the plant's report, filter the
# measurement (Kalman, optional), feed the estimator, drop a state older than one answered
# (and, with answer_every = n, all but every n-th new one), bring the servo's integral to the
# state's tick, place the window around the predicted arrival tick inside the horizon, run the
# predictor and the law over it from the inputs already sent (or hand the same to the MPC
# planner), refuse a non-finite plan, and remember what was sent. The time each answered state
# takes (wall time of the monotonic clock, a vDSO call of a few ns: a CPU-time clock is a
# system call, about 1 us, which would double the compiled loop's cost) is kept in a histogram.

cdef enum:
    COMPUTE_BINS = 3000  # 1 % wide, from 10 ns: up to 1e-8 e^30 s


cdef inline double monotonic_s() noexcept nogil:
    cdef timespec ts
    clock_gettime(CLOCK_MONOTONIC, &ts)
    return ts.tv_sec + 1e-9 * ts.tv_nsec

cdef enum:
    RTT_BINS_MAX = 1 << 24


cdef class ReferenceWindow:
    """A reference sampled on ticks ``base .. base + n - 1`` (n_axes, n, 3), moved on demand.

    Tables are computed by the reference object's ``at(times)`` on whole tick ranges, so the
    value of tick k is the same whichever window it was computed in.
    """

    cdef public object reference
    cdef public double dt
    cdef public i64 base, length, span
    cdef public object table
    cdef double[:, :, ::1] tv

    def __init__(self, reference, double time_step, i64 span=4096):
        self.reference = reference
        self.dt = time_step
        self.span = max(span, 16)
        self.base = 0
        self.length = 0
        self._fill(0, self.span)

    def _fill(self, i64 lo, i64 hi):
        t = np.arange(lo, hi, dtype=np.float64) * self.dt
        tab = np.ascontiguousarray(self.reference.at(t), dtype=np.float64)
        if tab.ndim != 3:
            raise ValueError("a reference's at() must return (n_axes, n, columns)")
        self.table = tab
        self.tv = tab
        self.base = lo
        self.length = hi - lo

    cpdef int ensure(self, i64 lo, i64 hi) except -1:
        """Make ticks ``lo .. hi - 1`` available."""
        if lo < 0:
            lo = 0
        if lo >= self.base and hi <= self.base + self.length:
            return 0
        self._fill(lo, max(hi, lo + self.span))
        return 0

    def at_ticks(self, i64 lo, i64 hi):
        """The table of ticks ``lo .. hi - 1`` (n_axes, hi - lo, columns)."""
        self.ensure(lo, hi)
        return self.table[:, lo - self.base : hi - self.base]


cdef class ControllerCore:
    """State and parameters of a control unit for ``n_axes`` axes sharing one RTT."""

    cdef public int n_axes, horizon, width, half, answer_every
    cdef public bint use_estimator, servo, kalman
    cdef PlanFlags flags
    cdef Law law
    cdef public double k1, k2, k3, limit, dt, alpha
    # the servo's integral of the position error, at tick z_tick (the newest fresh state)
    cdef public object z, z_x1
    cdef double[::1] zv
    cdef double[::1] zx
    cdef public i64 z_tick
    # the Kalman filter: estimate and covariance at tick kf_tick
    cdef public object kf_x, kf_p, kf_innovation, filtered
    cdef double[:, ::1] kx
    cdef double[:, :, ::1] kp
    cdef double[:, ::1] kin
    cdef double[:, ::1] frow
    cdef public double kf_accel_std, kf_noise1, kf_noise2
    cdef public i64 kf_tick, kf_skipped, kf_gap_ticks
    # a planner in Python (the MPC) instead of the compiled law, and the compute times
    cdef public object planner, buf_arr
    cdef public object compute_hist
    cdef i64[::1] chist
    cdef public i64 n_compute
    cdef public EstimatorCore estimator
    cdef public object theta
    cdef double[:, ::1] th
    cdef public double rtt_ticks
    cdef public i64 n_rtt, last_rtt_sample, rtt_sum
    cdef public object rtt_hist
    cdef i64[::1] hist
    cdef public i64 rtt_beyond
    cdef public i64 newest_answer_seen, newest_state, fresh_states
    cdef double[:, ::1] buf
    cdef public i64 buf_len, base, plan_end
    cdef double[::1] plan_last
    cdef public object out
    cdef double[:, ::1] ov
    cdef public i64 a, s
    cdef public i64 packets_sent, old_states, unanswered_states, horizon_overruns, nonfinite_plans

    def __init__(
        self,
        int n_axes,
        *,
        double time_step,
        gain,
        int horizon=100,
        int delay_margin=16,
        bint use_predictor=True,
        bint use_integrator=True,
        bint use_old_control=True,
        bint delayed_lqr=False,
        bint use_estimator=True,
        int answer_every=1,
        double forgetting_factor=0.98,
        double estimator_p0=1.0,
        int baseline_ticks=1,
        double initial_rtt_s=0.0,
        double rtt_smoothing=1.0,
        bint servo=False,
        double accel_limit=INFINITY,
        bint kalman=False,
        double kalman_accel_std=0.02,
        kalman_noise_std=(1e-3, 1e-3),
        planner=None,
    ):
        if delay_margin > horizon or delay_margin < 1:
            raise ValueError(f"delay_margin ({delay_margin}) must be 1..horizon ({horizon})")
        g = np.asarray(gain, dtype=np.float64).ravel()
        self.n_axes = n_axes
        self.horizon = horizon
        self.width = delay_margin
        self.half = delay_margin // 2
        self.answer_every = answer_every
        self.flags.integrator = use_integrator
        self.flags.use_predictor = use_predictor
        self.flags.use_old_control = use_old_control
        self.flags.delayed_lqr = delayed_lqr
        if servo and g.shape[0] < 3:
            raise ValueError("the servo needs a gain (k1, k2, k3)")
        self.k1 = g[0]
        self.k2 = g[1]
        self.k3 = g[2] if servo else 0.0
        self.servo = servo
        self.limit = accel_limit
        self.law.k1 = self.k1
        self.law.k2 = self.k2
        self.law.k3 = self.k3
        self.law.limit = accel_limit
        self.law.servo = servo
        self.z = np.zeros(n_axes)
        self.z_x1 = np.zeros(n_axes)
        self.zv = self.z
        self.zx = self.z_x1
        self.z_tick = -1
        self.kalman = kalman
        noise = np.maximum(np.asarray(kalman_noise_std, dtype=np.float64).ravel(), 1e-9)
        if kalman_accel_std < 0 or noise.shape[0] != 2:
            raise ValueError("kalman: accel_std >= 0 and noise_std (position, velocity) >= 0")
        self.kf_accel_std = kalman_accel_std
        self.kf_noise1 = noise[0]
        self.kf_noise2 = noise[1]
        self.kf_x = np.zeros((n_axes, 2))
        self.kf_p = np.zeros((n_axes, 2, 2))
        self.kf_innovation = np.zeros((n_axes, 2))
        self.filtered = np.zeros((n_axes, 4))
        self.kx = self.kf_x
        self.kp = self.kf_p
        self.kin = self.kf_innovation
        self.frow = self.filtered
        self.kf_tick = -1
        self.kf_skipped = 0
        self.kf_gap_ticks = 0
        self.planner = planner
        self.compute_hist = np.zeros(COMPUTE_BINS, dtype=np.int64)
        self.chist = self.compute_hist
        self.n_compute = 0
        self.dt = time_step
        self.alpha = rtt_smoothing
        self.use_estimator = use_estimator
        if use_estimator:
            self.estimator = EstimatorCore(
                n_axes, forgetting_factor=forgetting_factor, p0=estimator_p0,
                time_step=time_step, baseline_ticks=baseline_ticks,
            )
            self.theta = self.estimator.theta
        else:
            self.estimator = None
            self.theta = np.tile(np.array([1.0, 0.0, 0.0]), (n_axes, 1))
        self.th = self.theta
        self.rtt_ticks = initial_rtt_s / time_step
        self.n_rtt = 0
        self.last_rtt_sample = -1
        self.rtt_sum = 0
        self.rtt_hist = np.zeros(1024, dtype=np.int64)
        self.hist = self.rtt_hist
        self.rtt_beyond = 0
        self.newest_answer_seen = -1
        self.newest_state = -1
        self.fresh_states = 0
        self.buf_len = max(4 * (horizon + delay_margin), 1024)
        self.buf_arr = np.zeros((n_axes, self.buf_len))
        self.buf = self.buf_arr
        self.base = 0
        self.plan_end = 0
        self.plan_last = np.zeros(n_axes)
        self.out = np.empty((n_axes, delay_margin))
        self.ov = self.out
        self.a = 0
        self.s = 0
        self.packets_sent = 0
        self.old_states = 0
        self.unanswered_states = 0
        self.horizon_overruns = 0
        self.nonfinite_plans = 0

    @property
    def use_predictor(self):
        return self.flags.use_predictor

    @property
    def rtt_s(self):
        return self.rtt_ticks * self.dt

    def step(self, i64 tick, samples, i64 in_use_answer, i64 in_use_arrival, ReferenceWindow ref):
        """React to one state packet's fields; True when ``out`` holds a new window for ticks
        ``s .. s + M - 1`` (False: older than one answered, not answered, or non-finite)."""
        cdef double[:, ::1] sv = np.ascontiguousarray(samples, dtype=np.float64)
        if sv.shape[0] != self.n_axes or sv.shape[1] < 4:
            raise ValueError(f"samples must be ({self.n_axes}, 4), got {np.shape(samples)}")
        return ctrl_on_state(self, tick, sv, in_use_answer, in_use_arrival, ref)

    def rtt_percentile(self, double q):
        """The ``q``-th percentile of the RTT samples [ticks] (numpy's linear method)."""
        return rtt_percentile(self, q)

    def compute_percentile(self, double q):
        """The ``q``-th percentile of the time an answered state took [s] (the centre of its 1 %
        bin); NaN before the first."""
        cdef i64 k, cum = 0
        cdef double rank
        if self.n_compute == 0:
            return NAN
        rank = (q / 100.0) * (self.n_compute - 1)
        for k in range(COMPUTE_BINS):
            cum += self.chist[k]
            if cum > rank:
                return 1e-8 * exp((k + 0.5) / 100.0)
        return 1e-8 * exp(COMPUTE_BINS / 100.0)


cdef inline void record_compute(ControllerCore c, double seconds) noexcept:
    cdef i64 b = 0
    if seconds > 1e-8:
        b = <i64>(log(seconds / 1e-8) * 100.0)
    if b >= COMPUTE_BINS:
        b = COMPUTE_BINS - 1
    if b < 0:
        b = 0
    c.chist[b] += 1
    c.n_compute += 1


cdef inline double ctrl_sent(ControllerCore c, int ax, i64 j, double fallback) noexcept:
    """The input sent for tick ``j`` as the plant would hold it (clamped), or ``fallback``."""
    if j >= c.base and j < c.plan_end and j - c.base < c.buf_len:
        return clamp_limit(c.buf[ax, j - c.base], c.limit)
    return fallback


cdef inline void kf_predict(double* x, double* pc, double u, double t1, double t3, double p12, double p22,
                            double g1, double g2, double qa) noexcept nogil:
    """One tick of the filter's model: x (2,) and pc = (P11, P12, P22) under the held input u."""
    cdef double w = t1 * u + t3
    cdef double na, nb, nd
    x[0] = x[0] + p12 * x[1] + g1 * w
    x[1] = p22 * x[1] + g2 * w
    # P <- Phi P Phi' + q g g', Phi = [[1, p12], [0, p22]]
    na = pc[0] + 2.0 * p12 * pc[1] + p12 * p12 * pc[2] + qa * g1 * g1
    nb = p22 * pc[1] + p12 * p22 * pc[2] + qa * g1 * g2
    nd = p22 * p22 * pc[2] + qa * g2 * g2
    pc[0] = na
    pc[1] = nb
    pc[2] = nd


cdef inline void kf_correct(double* x, double* pc, double y1, double y2, double r1, double r2, double* innovation) noexcept nogil:
    """Correct x and pc with the measurement (y1, y2) of noise variances (r1, r2); Joseph form."""
    cdef double a = pc[0]
    cdef double b = pc[1]
    cdef double d = pc[2]
    cdef double n1 = y1 - x[0]
    cdef double n2 = y2 - x[1]
    cdef double sa = a + r1
    cdef double sd = d + r2
    cdef double det = sa * sd - b * b
    cdef double ia = sd / det
    cdef double ib = -b / det
    cdef double idd = sa / det
    cdef double k11 = a * ia + b * ib
    cdef double k12 = a * ib + b * idd
    cdef double k21 = b * ia + d * ib
    cdef double k22 = b * ib + d * idd
    cdef double m11, m12, m21, m22, t11, t12, t21, t22, pb, pb2
    x[0] = x[0] + k11 * n1 + k12 * n2
    x[1] = x[1] + k21 * n1 + k22 * n2
    m11 = 1.0 - k11
    m12 = -k12
    m21 = -k21
    m22 = 1.0 - k22
    t11 = m11 * a + m12 * b
    t12 = m11 * b + m12 * d
    t21 = m21 * a + m22 * b
    t22 = m21 * b + m22 * d
    pc[0] = t11 * m11 + t12 * m12 + k11 * k11 * r1 + k12 * k12 * r2
    pb = t11 * m21 + t12 * m22 + k11 * k21 * r1 + k12 * k22 * r2
    pb2 = t21 * m11 + t22 * m12 + k21 * k11 * r1 + k22 * k12 * r2
    pc[1] = 0.5 * (pb + pb2)
    pc[2] = t21 * m21 + t22 * m22 + k21 * k21 * r1 + k22 * k22 * r2
    innovation[0] = n1
    innovation[1] = n2


cdef void kalman_axis(ControllerCore c, int ax, i64 m, double* y, double u_last, double t1, double t2, double t3) noexcept:
    """Predict axis ``ax`` from kf_tick to ``m`` (the inputs sent for the ticks between, the
    plant's report for the last), then correct with ``y`` (control/kalman.py's form)."""
    cdef double p12, p22, g1, g2, u
    cdef double x[2]
    cdef double pc[3]
    cdef i64 j
    x[0] = c.kx[ax, 0]
    x[1] = c.kx[ax, 1]
    pc[0] = c.kp[ax, 0, 0]
    pc[1] = c.kp[ax, 0, 1]
    pc[2] = c.kp[ax, 1, 1]
    zoh_coefficients(t2, c.dt, &p12, &p22, &g1, &g2)
    for j in range(c.kf_tick, m):
        u = u_last if j == m - 1 else ctrl_sent(c, ax, j, u_last)
        kf_predict(x, pc, u, t1, t3, p12, p22, g1, g2, c.kf_accel_std * c.kf_accel_std)
    kf_correct(x, pc, y[0], y[1], c.kf_noise1 * c.kf_noise1, c.kf_noise2 * c.kf_noise2, &c.kin[ax, 0])
    c.kx[ax, 0] = x[0]
    c.kx[ax, 1] = x[1]
    c.kp[ax, 0, 0] = pc[0]
    c.kp[ax, 0, 1] = pc[1]
    c.kp[ax, 1, 0] = pc[1]
    c.kp[ax, 1, 1] = pc[2]


def kalman_observe(x, p, y, inputs, theta, double dt, double accel_std, noise_std, innovation):
    """Predict one axis's estimate ``x`` (2,) and covariance ``p`` (2, 2) through the held
    ``inputs`` (n,), oldest first, then correct with ``y`` (>= 2,); in place, ``innovation``
    (2,) the correction's ``y - x_predicted``. The compiled rule the control unit runs
    (noise std floored at 1e-9); control/kalman.py's numpy form is its oracle."""
    cdef double[::1] xv = x
    cdef double[:, ::1] pv = p
    cdef double[::1] yv = np.ascontiguousarray(y, dtype=np.float64)
    cdef double[::1] uv = np.ascontiguousarray(inputs, dtype=np.float64)
    cdef double[::1] th = np.ascontiguousarray(theta, dtype=np.float64)
    cdef double[::1] nv = np.maximum(np.ascontiguousarray(noise_std, dtype=np.float64), 1e-9)
    cdef double[::1] iv = innovation
    cdef double p12, p22, g1, g2
    cdef double pc[3]
    cdef double xx[2]
    cdef Py_ssize_t j
    xx[0] = xv[0]
    xx[1] = xv[1]
    pc[0] = pv[0, 0]
    pc[1] = pv[0, 1]
    pc[2] = pv[1, 1]
    zoh_coefficients(th[1], dt, &p12, &p22, &g1, &g2)
    for j in range(uv.shape[0]):
        kf_predict(xx, pc, uv[j], th[0], th[2], p12, p22, g1, g2, accel_std * accel_std)
    kf_correct(xx, pc, yv[0], yv[1], nv[0] * nv[0], nv[1] * nv[1], &iv[0])
    xv[0] = xx[0]
    xv[1] = xx[1]
    pv[0, 0] = pc[0]
    pv[0, 1] = pc[1]
    pv[1, 0] = pc[1]
    pv[1, 1] = pc[2]


cdef bint ctrl_filter(ControllerCore c, i64 m, double[:, ::1] samples) noexcept:
    """Filter the state of tick ``m`` into ``c.frow`` (x1, x2, x2 of tick m - 1 or NaN, the
    input reported); False for a state not newer than the filter's (skipped, counted)."""
    cdef int ax
    cdef double x2_before
    if m <= c.kf_tick:
        c.kf_skipped += 1
        return False
    for ax in range(c.n_axes):
        x2_before = c.kx[ax, 1]
        if c.kf_tick < 0:
            c.kx[ax, 0] = samples[ax, 0]
            c.kx[ax, 1] = samples[ax, 1]
            c.kp[ax, 0, 0] = c.kf_noise1 * c.kf_noise1
            c.kp[ax, 0, 1] = 0.0
            c.kp[ax, 1, 0] = 0.0
            c.kp[ax, 1, 1] = c.kf_noise2 * c.kf_noise2
        else:
            kalman_axis(c, ax, m, &samples[ax, 0], samples[ax, 3], c.th[ax, 0], c.th[ax, 1], c.th[ax, 2])
        c.frow[ax, 0] = c.kx[ax, 0]
        c.frow[ax, 1] = c.kx[ax, 1]
        c.frow[ax, 2] = x2_before if c.kf_tick == m - 1 else NAN
        c.frow[ax, 3] = samples[ax, 3]
    if c.kf_tick >= 0:
        c.kf_gap_ticks += m - c.kf_tick - 1
    c.kf_tick = m
    return True


cdef int ctrl_integrate(ControllerCore c, i64 m, double[:, ::1] state, ReferenceWindow ref) except -1:
    """Bring the servo's integral from z_tick to tick ``m`` (a fresh state): the position of
    z_tick held through a gap, the inputs sent for its ticks and the one the plant reports for
    the last."""
    cdef int ax
    cdef i64 j
    cdef double u
    if c.z_tick >= 0 and m > c.z_tick:
        ref.ensure(c.z_tick, m)
        for ax in range(c.n_axes):
            for j in range(c.z_tick, m):
                u = state[ax, 3] if j == m - 1 else ctrl_sent(c, ax, j, state[ax, 3])
                c.zv[ax] = law_integrate(&c.law, c.zv[ax], c.zx[ax], u, ref.tv[ax, j - ref.base, REF_POS], c.dt)
    for ax in range(c.n_axes):
        c.zx[ax] = state[ax, 0]
    c.z_tick = m
    return 0


cdef int ctrl_rtt(ControllerCore c, i64 ans, i64 arr) except -1:
    """One RTT sample when the plant reports a control packet newer than any before."""
    cdef i64 sample
    cdef i64 n
    if not (ans > c.newest_answer_seen and arr >= ans):
        return 0
    c.newest_answer_seen = ans
    sample = arr - ans
    c.n_rtt += 1
    c.last_rtt_sample = sample
    c.rtt_sum += sample
    if sample >= c.hist.shape[0]:
        n = c.hist.shape[0]
        while n <= sample and n < RTT_BINS_MAX:
            n *= 2
        if n > c.hist.shape[0]:
            grown = np.zeros(n, dtype=np.int64)
            grown[: c.hist.shape[0]] = c.rtt_hist
            c.rtt_hist = grown
            c.hist = grown
    if sample < c.hist.shape[0]:
        c.hist[sample] += 1
    else:
        c.rtt_beyond += 1
        c.hist[c.hist.shape[0] - 1] += 1
    if c.n_rtt == 1:
        c.rtt_ticks = <double>sample
    else:
        c.rtt_ticks += c.alpha * (sample - c.rtt_ticks)
    return 0


cdef double rtt_percentile(ControllerCore c, double q) except? -1.0:
    """numpy.percentile(samples, q) from the histogram (linear interpolation)."""
    cdef double idx
    cdef i64 lo, k, cum
    cdef double vlo = NAN, vhi = NAN
    cdef double frac, diff
    if c.n_rtt == 0:
        return NAN
    idx = (q / 100.0) * (c.n_rtt - 1)
    lo = <i64>floor(idx)
    frac = idx - lo
    cum = 0
    for k in range(c.hist.shape[0]):
        cum += c.hist[k]
        if vlo != vlo and cum > lo:
            vlo = <double>k
        if cum > lo + 1:
            vhi = <double>k
            break
    if vhi != vhi:
        vhi = vlo
    diff = vhi - vlo
    # numpy's _lerp
    if frac >= 0.5:
        return vhi - diff * (1.0 - frac)
    return vlo + diff * frac


cdef double* ctrl_planned(ControllerCore c, i64 m, i64 a) noexcept:
    """Inputs already sent for ticks m .. a-1 (the last value held past the newest window),
    as a row of the timeline buffer (axis stride buf_len)."""
    cdef i64 need = a
    cdef i64 nkeep, lo, j
    cdef int ax
    if c.plan_end > need:
        need = c.plan_end
    if m + c.horizon > need:
        need = m + c.horizon
    need -= c.base
    if need > c.buf_len:
        if c.plan_end > m:
            nkeep = c.plan_end - m
            for ax in range(c.n_axes):
                for j in range(nkeep):
                    c.buf[ax, j] = c.buf[ax, m - c.base + j]
                for j in range(nkeep, c.buf_len):
                    c.buf[ax, j] = 0.0
        else:
            for ax in range(c.n_axes):
                for j in range(c.buf_len):
                    c.buf[ax, j] = 0.0
        c.base = m
    if c.plan_end < a:
        lo = (c.plan_end if c.plan_end > m else m) - c.base
        for ax in range(c.n_axes):
            for j in range(lo, a - c.base):
                c.buf[ax, j] = c.plan_last[ax]
    return &c.buf[0, m - c.base]


cdef bint ctrl_on_state(
    ControllerCore c, i64 m, double[:, ::1] samples, i64 ans, i64 arr, ReferenceWindow ref
) except -1:
    """One state packet: True when ``c.out`` holds the new window (ticks ``c.s ..``)."""
    cdef i64 a, a_max, s, end, j
    cdef int ax
    cdef double* planned
    cdef bint finite = True
    cdef int width = c.width
    cdef double t0 = monotonic_s()
    cdef double[:, ::1] state = samples
    # 1. RTT: the plant reports the newest packet it holds and the tick it arrived
    ctrl_rtt(c, ans, arr)
    # 2. the filter (a reordered state is skipped), then the estimator: every packet carries
    #    one regression sample per axis, filtered when there is a filter
    if c.kalman:
        if ctrl_filter(c, m, samples):
            state = c.frow
            if c.estimator is not None:
                est_observe(c.estimator, m, state)
    elif c.estimator is not None:
        est_observe(c.estimator, m, samples)
    if m <= c.newest_state:
        c.old_states += 1
        return False
    c.newest_state = m
    c.fresh_states += 1
    if c.servo:
        ctrl_integrate(c, m, state, ref)
    if (c.fresh_states - 1) % c.answer_every != 0:
        c.unanswered_states += 1
        return False
    # 3. the window, centred on the predicted arrival tick, inside the horizon
    a = m + <i64>floor(c.rtt_ticks + 0.5)
    a_max = m + c.horizon - width + c.half
    if a > a_max:
        a = a_max
        c.horizon_overruns += 1
    s = a - c.half if a - c.half > m else m
    # 4. predictor + law over the horizon (or the planner: the same inputs, its own rule)
    planned = ctrl_planned(c, m, a)
    if c.planner is not None:
        c.planner.plan(
            m, a, s, np.array(state[:, :2]), np.array(c.th),
            c.buf_arr[:, m - c.base : a - c.base], c.out,
        )
    else:
        ref.ensure(m, s + width)
        if c.servo and ref.tv.shape[2] < 3:
            raise ValueError("the servo needs the reference's acceleration (a third column)")
        for ax in range(c.n_axes):
            plan_axis(
                state[ax, 0], state[ax, 1], c.zv[ax], c.th[ax, 0], c.th[ax, 1], c.th[ax, 2], &c.law,
                c.dt, c.flags, m, a, s, planned + ax * c.buf_len, &ref.tv[ax, 0, 0], ref.base,
                ref.tv.shape[2], &c.ov[ax, 0], width,
            )
    for ax in range(c.n_axes):
        for j in range(width):
            if not isfinite(c.ov[ax, j]):
                finite = False
    if not finite:
        # a broken model (an estimator gone non-finite, say) never reaches the plant
        c.nonfinite_plans += 1
        return False
    # 5. remember what the plant will apply
    end = s + width
    for ax in range(c.n_axes):
        for j in range(a, end):
            c.buf[ax, j - c.base] = c.ov[ax, j - s]
        c.plan_last[ax] = c.ov[ax, width - 1]
    c.plan_end = end
    c.a = a
    c.s = s
    c.packets_sent += 1
    record_compute(c, monotonic_s() - t0)
    return True
