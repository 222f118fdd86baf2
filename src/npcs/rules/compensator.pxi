# The delay compensator at the plant: which value of which control packet to apply.
#
# It keeps the newest control packet, newest by the state it answers, so a late, reordered
# packet never replaces a newer one, and applies that packet's value for the current tick.
# Before the newest packet's window starts it falls back to the packet it replaced; past the
# window's end it holds the last value (the paper) or, with a brake timeout, holds it for that
# long and then brakes to rest with local velocity damping. A non-finite value is never
# applied (the plant brakes instead). Every input is clamped to the acceleration limit.


cdef class CompensatorCore:
    """State of a compensator; see :func:`comp_receive` and :func:`comp_input`."""

    cdef public int n_axes
    cdef public double accel_limit, brake_gain
    cdef public i64 brake_timeout
    cdef public bint has_newest, has_prev, braking, clamped
    cdef public i64 c_answer, c_start, c_arrival, p_start
    cdef public int c_width, p_width
    cdef double[:, ::1] c_vals
    cdef double[:, ::1] p_vals
    cdef public object u
    cdef double[::1] uv
    cdef public i64 accepted, stale, empty_ticks, hold_ticks, early_ticks
    cdef public i64 brake_ticks, brake_trips, clamps, nonfinite_inputs, last_brake_tick

    def __init__(self, int n_axes=1, *, double accel_limit=INFINITY, brake_timeout_ticks=None, double brake_gain=5.0):
        if not 1 <= n_axes <= 64:
            raise ValueError(f"n_axes must be 1..64, got {n_axes}")
        self.n_axes = n_axes
        self.accel_limit = accel_limit
        self.brake_gain = brake_gain
        self.brake_timeout = -1 if brake_timeout_ticks is None else int(brake_timeout_ticks)
        self.has_newest = False
        self.has_prev = False
        self.braking = False
        self.clamped = False
        self.c_answer = -1
        self.c_start = 0
        self.c_arrival = -1
        self.p_start = 0
        self.c_width = 0
        self.p_width = 0
        self.c_vals = np.zeros((n_axes, 16))
        self.p_vals = np.zeros((n_axes, 16))
        self.u = np.zeros(n_axes)
        self.uv = self.u
        self.accepted = 0
        self.stale = 0
        self.empty_ticks = 0
        self.hold_ticks = 0
        self.early_ticks = 0
        self.brake_ticks = 0
        self.brake_trips = 0
        self.clamps = 0
        self.nonfinite_inputs = 0
        self.last_brake_tick = -1

    @property
    def in_use_answer(self):
        """The state tick the packet in use answers, -1 when none."""
        return self.c_answer if self.has_newest else -1

    @property
    def in_use_arrival(self):
        """The tick the packet in use arrived, -1 when none."""
        return self.c_arrival if self.has_newest else -1

    def newest_values(self):
        """A copy of the values of the packet in use (n_axes, width), or None."""
        return np.array(self.c_vals[:, : self.c_width]) if self.has_newest else None

    def offer(self, i64 answer, i64 start, values, i64 tick):
        """Offer a packet's fields; True when it became the packet in use."""
        cdef double[:, ::1] v = np.ascontiguousarray(values, dtype=np.float64)
        return comp_receive(self, answer, start, v, tick)

    def apply(self, i64 tick, velocity=None):
        """The input for ``tick`` (a fresh array; ``velocity`` [m/s] is needed to brake)."""
        cdef double[::1] vel
        if velocity is None:
            comp_input(self, tick, NULL)
        else:
            vel = np.ascontiguousarray(velocity, dtype=np.float64)
            if vel.shape[0] != self.n_axes:
                raise ValueError(f"velocity has {vel.shape[0]} axes, the compensator {self.n_axes}")
            comp_input(self, tick, &vel[0])
        return np.array(self.uv)


cdef int comp_store(CompensatorCore c, double[:, ::1] values) except -1:
    """Make the packet in use the previous one, and copy ``values`` in as the newest."""
    cdef double[:, ::1] spare = c.p_vals
    cdef int w = values.shape[1]
    cdef Py_ssize_t ax, j
    c.p_vals = c.c_vals
    c.p_width = c.c_width
    c.p_start = c.c_start
    if spare.shape[1] < w:
        spare = np.zeros((c.n_axes, max(w, 2 * spare.shape[1])))
    for ax in range(c.n_axes):
        for j in range(w):
            spare[ax, j] = values[ax, j]
    c.c_vals = spare
    c.c_width = w
    return 0


cdef bint comp_receive(CompensatorCore c, i64 answer, i64 start, double[:, ::1] values, i64 tick) except -1:
    """Take a packet that became available at ``tick``; False if it is not newer (or has the
    wrong number of axes), and counted as stale."""
    if values.shape[0] != c.n_axes or values.shape[1] < 1:
        c.stale += 1
        return False
    if c.has_newest and answer <= c.c_answer:
        c.stale += 1
        return False
    c.has_prev = c.has_newest
    comp_store(c, values)
    c.has_newest = True
    c.c_answer = answer
    c.c_start = start
    c.c_arrival = tick
    c.accepted += 1
    return True


cdef inline void comp_brake(CompensatorCore c, double* velocity) noexcept:
    cdef Py_ssize_t ax
    c.braking = True
    for ax in range(c.n_axes):
        c.uv[ax] = 0.0 if velocity == NULL else -c.brake_gain * velocity[ax]


cdef void comp_input(CompensatorCore c, i64 tick, double* velocity) noexcept:
    """The input to hold over ``tick``, into ``c.u``; ``velocity`` may be NULL (brake to 0)."""
    cdef bint was_braking = c.braking
    cdef i64 idx, j
    cdef Py_ssize_t ax
    cdef int n = c.c_width
    cdef bint finite = True
    cdef double lim = c.accel_limit
    c.braking = False
    if not c.has_newest:
        c.empty_ticks += 1
        for ax in range(c.n_axes):
            c.uv[ax] = 0.0
        if c.brake_timeout >= 0 and tick > c.brake_timeout:
            comp_brake(c, velocity)
    else:
        idx = tick - c.c_start
        if idx < 0:
            c.early_ticks += 1
            if c.has_prev and tick >= c.p_start:
                j = tick - c.p_start
                if j > c.p_width - 1:
                    j = c.p_width - 1
                for ax in range(c.n_axes):
                    c.uv[ax] = c.p_vals[ax, j]
            else:
                for ax in range(c.n_axes):
                    c.uv[ax] = c.c_vals[ax, 0]
        elif idx < n:
            for ax in range(c.n_axes):
                c.uv[ax] = c.c_vals[ax, idx]
        else:
            c.hold_ticks += 1
            if c.brake_timeout >= 0 and idx - n >= c.brake_timeout:
                comp_brake(c, velocity)
            else:
                for ax in range(c.n_axes):
                    c.uv[ax] = c.c_vals[ax, n - 1]
    for ax in range(c.n_axes):
        if not isfinite(c.uv[ax]):
            finite = False
    if not finite:
        c.nonfinite_inputs += 1
        comp_brake(c, velocity)
        for ax in range(c.n_axes):
            if not isfinite(c.uv[ax]):
                c.uv[ax] = 0.0
    if c.braking:
        c.brake_ticks += 1
        c.last_brake_tick = tick
        if not was_braking:
            c.brake_trips += 1
    c.clamped = False
    for ax in range(c.n_axes):
        if fabs(c.uv[ax]) > lim:
            c.clamped = True
    if c.clamped:
        c.clamps += 1
        for ax in range(c.n_axes):
            c.uv[ax] = clamp_limit(c.uv[ax], lim)
