# The plant's side of a tick, and the axis plant and the ideal law themselves.
#
# Every runner (the offline engines, the real-time plant node) runs a tick the same way:
#   1. sample: the state packet reports y[k], the velocity measured at k-1, the input applied
#      over k-1, and which control packet is in use (answer tick, arrival tick);
#   2. offer the packets that arrived to the compensator;
#   3. apply the compensator's input; the plant (which may brake on its own limits) reports
#      what it applied, and the next state packet carries that.
# The ideal twin runs locally on the same schedule and noise with the same controller and no
# network: the paper's u = -K (y - r), clamped, or (servo, filter, MPC) a control unit that
# answers each state at once, its window's first input applied (IdealLaw).


cdef enum:
    FLAG_BRAKING = 1
    FLAG_CLAMPED = 2


cdef class PlantSide:
    """What the plant's side remembers between ticks for its state packets."""

    cdef public int n_axes
    cdef public object y2_prev, u_prev
    cdef double[::1] y2p
    cdef double[::1] up
    cdef public int flags

    def __init__(self, int n_axes):
        self.n_axes = n_axes
        self.y2_prev = np.zeros(n_axes)
        self.u_prev = np.zeros(n_axes)
        self.y2p = self.y2_prev
        self.up = self.u_prev
        self.flags = 0

    def samples(self, y):
        """The state packet's samples (n_axes, 4) for the measurement ``y`` (n_axes, 2)."""
        cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
        out = np.empty((self.n_axes, 4))
        cdef double[:, ::1] ov = out
        plant_samples(self, &yv[0, 0], yv.shape[1], &ov[0, 0])
        return out

    def applied(self, CompensatorCore comp, y, applied, bint plant_braking=False):
        """After the plant stepped: remember the measured velocity and what it applied, and
        the flags the next state packet carries."""
        cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
        cdef double[::1] av = np.ascontiguousarray(applied, dtype=np.float64)
        plant_applied(self, comp, &yv[0, 0], yv.shape[1], &av[0], plant_braking)


cdef void plant_samples(PlantSide ps, double* y, int y_stride, double* out) noexcept:
    cdef int ax
    for ax in range(ps.n_axes):
        out[4 * ax] = y[ax * y_stride]
        out[4 * ax + 1] = y[ax * y_stride + 1]
        out[4 * ax + 2] = ps.y2p[ax]
        out[4 * ax + 3] = ps.up[ax]


cdef void plant_applied(PlantSide ps, CompensatorCore comp, double* y, int y_stride, double* applied, bint plant_braking) noexcept:
    cdef int ax
    for ax in range(ps.n_axes):
        ps.y2p[ax] = y[ax * y_stride + 1]
        ps.up[ax] = applied[ax]
    ps.flags = (FLAG_BRAKING if comp.braking or plant_braking else 0) | (FLAG_CLAMPED if comp.clamped else 0)


cdef inline double ideal_input(double y1, double y2, double r1, double r2, double k1, double k2, double limit) noexcept nogil:
    """The local loop's law ``u = -K (y - r)``, clamped."""
    cdef double u = -((y1 - r1) * k1 + (y2 - r2) * k2)
    return clamp_limit(u, limit)


cdef class IdealLaw:
    """The ideal loop's controller for ``n_axes`` axes.

    ``unit`` None: the paper's law ``u = -K (y - r)``, clamped at ``limit``. Otherwise a
    control unit (the same kind, tracking and filter as the networked one) that sees every
    state of the ideal twin at once, with no delay: its window starts at the state's tick and
    its first input is applied (clamped); with no answer (a non-finite plan) the last input
    is held. Both are the same law: at zero delay the predictor has nothing to predict.
    """

    cdef public ControllerCore unit
    cdef public int n_axes
    cdef public double k1, k2, limit
    cdef public object y2_prev, u_prev, samples, last
    cdef double[::1] y2p
    cdef double[::1] up
    cdef double[::1] lastv
    cdef double[:, ::1] sm

    def __init__(self, int n_axes, gain, double limit, ControllerCore unit=None):
        g = np.asarray(gain, dtype=np.float64).ravel()
        self.n_axes = n_axes
        self.k1 = g[0]
        self.k2 = g[1]
        self.limit = limit
        self.unit = unit
        self.y2_prev = np.zeros(n_axes)
        self.u_prev = np.zeros(n_axes)
        self.last = np.zeros(n_axes)
        self.samples = np.zeros((n_axes, 4))
        self.y2p = self.y2_prev
        self.up = self.u_prev
        self.lastv = self.last
        self.sm = self.samples

    cdef int compute(self, i64 k, double* y, int stride, ReferenceWindow ref, double* out) except -1:
        cdef int ax
        cdef double* r
        if self.unit is None:
            ref.ensure(k, k + 1)
            for ax in range(self.n_axes):
                r = &ref.tv[ax, k - ref.base, 0]
                out[ax] = ideal_input(y[ax * stride], y[ax * stride + 1], r[0], r[1], self.k1, self.k2, self.limit)
            return 0
        for ax in range(self.n_axes):
            self.sm[ax, 0] = y[ax * stride]
            self.sm[ax, 1] = y[ax * stride + 1]
            self.sm[ax, 2] = self.y2p[ax]
            self.sm[ax, 3] = self.up[ax]
        if ctrl_on_state(self.unit, k, self.sm, -1, -1, ref):
            for ax in range(self.n_axes):
                self.lastv[ax] = clamp_limit(self.unit.ov[ax, 0], self.limit)
        for ax in range(self.n_axes):
            out[ax] = self.lastv[ax]
        return 0

    cdef void applied(self, double* y, int stride, double* u) noexcept:
        cdef int ax
        for ax in range(self.n_axes):
            self.y2p[ax] = y[ax * stride + 1]
            self.up[ax] = u[ax]

    def inputs(self, i64 k, y, ReferenceWindow ref):
        """The ideal inputs (n_axes,) for the ideal twin's measurement ``y`` (n_axes, >= 2) at tick k."""
        cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
        out = np.empty(self.n_axes)
        cdef double[::1] ov = out
        self.compute(k, &yv[0, 0], yv.shape[1], ref, &ov[0])
        return out

    def record_applied(self, y, u):
        """After the ideal twin stepped: its measurement and the input it held, for the next state."""
        cdef double[:, ::1] yv = np.ascontiguousarray(y, dtype=np.float64)
        cdef double[::1] uv = np.ascontiguousarray(u, dtype=np.float64)
        self.applied(&yv[0, 0], yv.shape[1], &uv[0])


cdef inline void axis_step(double* x1, double* x2, double phi12, double phi22, double g1, double g2, double t1, double t3, double u) noexcept nogil:
    """Exact (ZOH) step of x1' = x2, x2' = theta1 u + theta2 x2 + theta3 over one tick."""
    cdef double w = t1 * u + t3
    cdef double v = x2[0]
    x1[0] += phi12 * v + g1 * w
    x2[0] = phi22 * v + g2 * w


def axis_rollout(x0, u, theta, double dt):
    """The axis model's states from ``x0`` under the held inputs ``u`` (n,) with ``theta``
    (3,), bias included: (n + 1, 2), the plant's own exact step."""
    cdef double[::1] uv = np.ascontiguousarray(u, dtype=np.float64)
    cdef double p12, p22, g1, g2
    cdef double x1 = float(x0[0])
    cdef double x2 = float(x0[1])
    cdef double t1 = float(theta[0])
    cdef double t3 = float(theta[2])
    out = np.empty((uv.shape[0] + 1, 2))
    cdef double[:, ::1] ov = out
    cdef Py_ssize_t j
    zoh_coefficients(float(theta[1]), dt, &p12, &p22, &g1, &g2)
    ov[0, 0] = x1
    ov[0, 1] = x2
    for j in range(uv.shape[0]):
        axis_step(&x1, &x2, p12, p22, g1, g2, t1, t3, uv[j])
        ov[j + 1, 0] = x1
        ov[j + 1, 1] = x2
    return out


def axis_coefficients(theta, double dt):
    """Per tick (phi12, phi22, g1, g2, theta1, theta3) of the exact step, for rows of theta."""
    cdef double[:, ::1] th = np.ascontiguousarray(theta, dtype=np.float64)
    out = np.empty((th.shape[0], 6))
    cdef double[:, ::1] ov = out
    cdef Py_ssize_t k
    cdef double p12, p22, g1, g2
    for k in range(th.shape[0]):
        zoh_coefficients(th[k, 1], dt, &p12, &p22, &g1, &g2)
        ov[k, 0] = p12
        ov[k, 1] = p22
        ov[k, 2] = g1
        ov[k, 3] = g2
        ov[k, 4] = th[k, 0]
        ov[k, 5] = th[k, 2]
    return out


cdef class AxisState:
    """The axis plant's true state and its exact step."""

    cdef public double x1, x2

    def __init__(self, double x1=0.0, double x2=0.0):
        self.x1 = x1
        self.x2 = x2

    def step(self, coef_row, double u):
        """Hold ``u`` over one tick with that tick's coefficients (phi12, phi22, g1, g2, theta1, theta3)."""
        cdef double[::1] c = np.ascontiguousarray(coef_row, dtype=np.float64)
        axis_step(&self.x1, &self.x2, c[0], c[1], c[2], c[3], c[4], c[5], u)
