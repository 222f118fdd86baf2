# The control unit at the controller: a state packet in, a window of future inputs out.
#
# In the order of the block diagram: measure the RTT from the plant's report, feed the
# estimator, drop a state older than one answered (and, with answer_every = n, all but every
# n-th new one), place the window around the predicted arrival tick inside the horizon, run
# the predictor and the LQR over it from the inputs already sent, refuse a non-finite plan,
# and remember what was sent.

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
    cdef public bint use_estimator
    cdef PlanFlags flags
    cdef public double k1, k2, dt, alpha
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
        self.k1 = g[0]
        self.k2 = g[1]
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
        self.buf = np.zeros((n_axes, self.buf_len))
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
    # 1. RTT: the plant reports the newest packet it holds and the tick it arrived
    ctrl_rtt(c, ans, arr)
    # 2. estimator: every packet carries one regression sample per axis
    if c.estimator is not None:
        est_observe(c.estimator, m, samples)
    if m <= c.newest_state:
        c.old_states += 1
        return False
    c.newest_state = m
    c.fresh_states += 1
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
    # 4. predictor + LQR over the horizon
    planned = ctrl_planned(c, m, a)
    ref.ensure(m, s + width)
    for ax in range(c.n_axes):
        plan_axis(
            samples[ax, 0], samples[ax, 1], c.th[ax, 0], c.th[ax, 1], c.th[ax, 2], c.k1, c.k2, c.dt,
            c.flags, m, a, s, planned + ax * c.buf_len, &ref.tv[ax, 0, 0], ref.base, ref.tv.shape[2],
            &c.ov[ax, 0], width,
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
    return True
