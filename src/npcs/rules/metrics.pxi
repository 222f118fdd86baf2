# Metric accumulation over the per-tick trace rows, in a single pass (bounded memory).
#
# Every runner feeds each row of its trace (the columns of npcs.metrics.trace_columns) here;
# npcs.metrics turns the sums into the metrics. Sums are compensated (Neumaier), so a long run
# loses no precision to the order of the additions.

cdef enum:
    N_PER_AXIS = 15
    Q_X1 = 0
    Q_X2 = 1
    Q_X1_IDEAL = 2
    Q_R = 6
    Q_U = 7
    Q_U_IDEAL = 8
    Q_THETA = 9
    Q_THETA_HAT = 12
    N_WINDOWS = 8


cdef inline void neumaier(double* s, double* c, double x) noexcept nogil:
    cdef double t = s[0] + x
    if fabs(s[0]) >= fabs(x):
        c[0] += (s[0] - t) + x
    else:
        c[0] += (x - t) + s[0]
    s[0] = t


cdef class MetricsCore:
    """Running sums of one run's trace rows."""

    cdef public int n_axes, ncols
    cdef public double eval_start, accel_limit
    cdef public i64 first_eval, n_eval_planned, rows, n_eval
    cdef public bint nonfinite
    cdef double nominal[3]
    # eval-interval sums [value, compensation]
    cdef double sq[2]
    cdef double ref_sq[2]
    cdef double ideal_ref_sq[2]
    cdef public double max_err, ref_max, ideal_ref_max
    cdef double[:, ::1] sq_axes  # (n_axes, 2)
    cdef double[::1] max_axes
    cdef double theta_sq[3][2]
    cdef double nominal_sq[3][2]
    cdef double fwd[2]
    cdef double fb[2]
    cdef public i64 n_fwd, n_fb
    # growth windows over the evaluation interval
    cdef i64 bounds[N_WINDOWS + 1]
    cdef double win_sq[N_WINDOWS][2]
    cdef double win_t[N_WINDOWS][2]
    cdef i64 win_n[N_WINDOWS]
    # the last quarter of the evaluation interval: the clamp's limit cycle
    cdef public i64 tail_start, tail_n
    cdef i64[::1] tail_at, tail_ideal_at, tail_switches
    cdef double[::1] tail_last_sign

    def __init__(self, int n_axes, *, double time_step, i64 n_ticks, double eval_start, double accel_limit, nominal=(1.0, 0.0, 0.0)):
        cdef int i, w
        self.n_axes = n_axes
        self.ncols = 1 + N_PER_AXIS * n_axes + 4
        self.eval_start = eval_start
        self.accel_limit = accel_limit
        for i in range(3):
            self.nominal[i] = float(nominal[i])
        ticks = np.arange(n_ticks, dtype=np.float64) * time_step
        sel = np.flatnonzero(ticks >= eval_start - 1e-12)
        self.first_eval = int(sel[0]) if sel.size else n_ticks
        self.n_eval_planned = int(sel.size)
        self.rows = 0
        self.n_eval = 0
        self.nonfinite = False
        self.sq[0] = self.sq[1] = 0.0
        self.ref_sq[0] = self.ref_sq[1] = 0.0
        self.ideal_ref_sq[0] = self.ideal_ref_sq[1] = 0.0
        self.max_err = -INFINITY
        self.ref_max = -INFINITY
        self.ideal_ref_max = -INFINITY
        self.sq_axes = np.zeros((n_axes, 2))
        self.max_axes = np.full(n_axes, -INFINITY)
        for i in range(3):
            self.theta_sq[i][0] = self.theta_sq[i][1] = 0.0
            self.nominal_sq[i][0] = self.nominal_sq[i][1] = 0.0
        self.fwd[0] = self.fwd[1] = 0.0
        self.fb[0] = self.fb[1] = 0.0
        self.n_fwd = 0
        self.n_fb = 0
        # np.array_split's windows: the first (n % W) one longer
        q, r = divmod(self.n_eval_planned, N_WINDOWS)
        self.bounds[0] = 0
        for w in range(N_WINDOWS):
            self.bounds[w + 1] = self.bounds[w] + q + (1 if w < r else 0)
            self.win_sq[w][0] = self.win_sq[w][1] = 0.0
            self.win_t[w][0] = self.win_t[w][1] = 0.0
            self.win_n[w] = 0
        self.tail_start = self.n_eval_planned - self.n_eval_planned // 4
        self.tail_n = 0
        self.tail_at = np.zeros(n_axes, dtype=np.int64)
        self.tail_ideal_at = np.zeros(n_axes, dtype=np.int64)
        self.tail_switches = np.zeros(n_axes, dtype=np.int64)
        self.tail_last_sign = np.zeros(n_axes)

    def add_rows(self, rows):
        """Feed trace rows (n, ncols)."""
        cdef double[:, ::1] rv = np.ascontiguousarray(rows, dtype=np.float64)
        cdef Py_ssize_t i
        if rv.shape[0] and rv.shape[1] != self.ncols:
            raise ValueError(f"rows have {rv.shape[1]} columns, the trace {self.ncols}")
        for i in range(rv.shape[0]):
            metrics_add(self, &rv[i, 0])

    def sums(self):
        """The accumulated sums as plain Python values (see npcs.metrics)."""
        cdef int i, w
        return {
            "rows": self.rows,
            "n_eval": self.n_eval,
            "nonfinite": bool(self.nonfinite),
            "sq": self.sq[0] + self.sq[1],
            "ref_sq": self.ref_sq[0] + self.ref_sq[1],
            "ideal_ref_sq": self.ideal_ref_sq[0] + self.ideal_ref_sq[1],
            "max_err": self.max_err,
            "ref_max": self.ref_max,
            "ideal_ref_max": self.ideal_ref_max,
            "sq_axes": [self.sq_axes[i, 0] + self.sq_axes[i, 1] for i in range(self.n_axes)],
            "max_axes": [self.max_axes[i] for i in range(self.n_axes)],
            "theta_sq": [self.theta_sq[i][0] + self.theta_sq[i][1] for i in range(3)],
            "nominal_sq": [self.nominal_sq[i][0] + self.nominal_sq[i][1] for i in range(3)],
            "fwd": self.fwd[0] + self.fwd[1],
            "n_fwd": self.n_fwd,
            "fb": self.fb[0] + self.fb[1],
            "n_fb": self.n_fb,
            "win_sq": [self.win_sq[w][0] + self.win_sq[w][1] for w in range(N_WINDOWS)],
            "win_t": [self.win_t[w][0] + self.win_t[w][1] for w in range(N_WINDOWS)],
            "win_n": [self.win_n[w] for w in range(N_WINDOWS)],
            "n_eval_planned": self.n_eval_planned,
            "tail_n": self.tail_n,
            "tail_at": [int(self.tail_at[i]) for i in range(self.n_axes)],
            "tail_ideal_at": [int(self.tail_ideal_at[i]) for i in range(self.n_axes)],
            "tail_switches": [int(self.tail_switches[i]) for i in range(self.n_axes)],
        }


cdef void metrics_add(MetricsCore mc, double* row) noexcept:
    """One trace row (t, per-axis quantities axis by axis within each, shared columns)."""
    cdef int n = mc.n_axes
    cdef int ax, i, w
    cdef double t = row[0]
    cdef double e, e2, ref2, iref2, d, dist, u, ui, sgn
    cdef double lim = mc.accel_limit * (1.0 - 1e-12)
    cdef i64 j
    cdef int shared = 1 + N_PER_AXIS * n
    mc.rows += 1
    for ax in range(n):
        if not (isfinite(row[1 + Q_X1 * n + ax]) and isfinite(row[1 + Q_X2 * n + ax]) and isfinite(row[1 + Q_U * n + ax])):
            mc.nonfinite = True
    d = row[shared + 1]
    if isfinite(d):
        neumaier(&mc.fwd[0], &mc.fwd[1], d)
        mc.n_fwd += 1
    d = row[shared + 2]
    if isfinite(d):
        neumaier(&mc.fb[0], &mc.fb[1], d)
        mc.n_fb += 1
    if not (t >= mc.eval_start - 1e-12):
        return
    j = mc.n_eval
    mc.n_eval += 1
    e2 = 0.0
    ref2 = 0.0
    iref2 = 0.0
    for ax in range(n):
        e = row[1 + Q_X1 * n + ax] - row[1 + Q_X1_IDEAL * n + ax]
        e2 += e * e
        neumaier(&mc.sq_axes[ax, 0], &mc.sq_axes[ax, 1], e * e)
        if mc.max_axes[ax] == mc.max_axes[ax] and (fabs(e) > mc.max_axes[ax] or e != e):
            mc.max_axes[ax] = fabs(e)  # a NaN stays, as numpy's max would keep it
        d = row[1 + Q_X1 * n + ax] - row[1 + Q_R * n + ax]
        ref2 += d * d
        d = row[1 + Q_X1_IDEAL * n + ax] - row[1 + Q_R * n + ax]
        iref2 += d * d
        for i in range(3):
            d = row[1 + (Q_THETA_HAT + i) * n + ax] - row[1 + (Q_THETA + i) * n + ax]
            neumaier(&mc.theta_sq[i][0], &mc.theta_sq[i][1], d * d)
            d = row[1 + (Q_THETA + i) * n + ax] - mc.nominal[i]
            neumaier(&mc.nominal_sq[i][0], &mc.nominal_sq[i][1], d * d)
    neumaier(&mc.sq[0], &mc.sq[1], e2)
    neumaier(&mc.ref_sq[0], &mc.ref_sq[1], ref2)
    neumaier(&mc.ideal_ref_sq[0], &mc.ideal_ref_sq[1], iref2)
    dist = sqrt(e2)
    if mc.max_err == mc.max_err and (dist > mc.max_err or dist != dist):
        mc.max_err = dist
    dist = sqrt(ref2)
    if mc.ref_max == mc.ref_max and (dist > mc.ref_max or dist != dist):
        mc.ref_max = dist
    dist = sqrt(iref2)
    if mc.ideal_ref_max == mc.ideal_ref_max and (dist > mc.ideal_ref_max or dist != dist):
        mc.ideal_ref_max = dist
    for w in range(N_WINDOWS):
        if j < mc.bounds[w + 1]:
            neumaier(&mc.win_sq[w][0], &mc.win_sq[w][1], e2)
            neumaier(&mc.win_t[w][0], &mc.win_t[w][1], t)
            mc.win_n[w] += 1
            break
    if j >= mc.tail_start:
        mc.tail_n += 1
        for ax in range(n):
            u = row[1 + Q_U * n + ax]
            ui = row[1 + Q_U_IDEAL * n + ax]
            if fabs(ui) >= lim:
                mc.tail_ideal_at[ax] += 1
            if fabs(u) >= lim:
                mc.tail_at[ax] += 1
                sgn = 1.0 if u > 0.0 else -1.0 if u < 0.0 else 0.0
                if mc.tail_at[ax] > 1 and sgn != mc.tail_last_sign[ax]:
                    mc.tail_switches[ax] += 1
                mc.tail_last_sign[ax] = sgn
