# One direction of the network: delay function, loss, link rate and drop-tail queue.
#
# The same rule for the offline channels, the real-time loopback relay and the testbed's
# link emulator:
#   * a lost packet takes no room in the queue (loss is decided first);
#   * with a link rate, one packet is sent at a time; the queue holds the bytes not yet sent
#     (the packet being sent included) and a packet that does not fit is dropped (drop-tail);
#   * the packet arrives d(t) after its last bit left, d evaluated at the time t it entered
#     (relative to the channel's origin); with keep_order it never overtakes an earlier one.

cdef enum:
    DELAY_CONSTANT = 0
    DELAY_SINES = 1
    DELAY_TRACE = 2
    DELAY_DRAWN = 3  # one draw per delivered packet, in blocks (netem's distributions)
    DELAY_CALLABLE = 4  # a Python function of t (a user's own delay function)

cdef enum:
    LOSS_NONE = 0
    LOSS_BERNOULLI = 1
    LOSS_GILBERT = 2
    LOSS_DRAWN = 3  # one draw per packet, in blocks (netem's gemodel)


cdef inline double interp(double x, double[::1] xp, double[::1] fp) noexcept:
    """Linear interpolation with the end values held (numpy.interp's formula)."""
    cdef Py_ssize_t n = xp.shape[0]
    cdef Py_ssize_t lo, hi, mid
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    cdef double slope = (fp[hi] - fp[lo]) / (xp[hi] - xp[lo])
    return slope * (x - xp[lo]) + fp[lo]


cdef class ChannelCore:
    """State and parameters of one direction; see :func:`channel_transmit`."""

    cdef public int delay_kind, loss_kind
    cdef public double base, rate, p_gb, p_bg, rate_bps, queue_bytes, origin
    cdef public bint keep_order, bad
    cdef double[::1] omegas, phases, amplitudes, times, delays
    cdef UniformStream uniforms
    cdef object delay_source, loss_source, delay_fn
    cdef double[::1] dbuf
    cdef Py_ssize_t di, dn
    cdef cnp.uint8_t[::1] lbuf
    cdef Py_ssize_t li, ln
    cdef bint trace_loss
    cdef double[::1] lost_times
    cdef cnp.uint8_t[::1] lost_flags
    cdef public i64 sent, lost, queue_drops, bytes_sent
    cdef public double busy_until, last_due, wait_s, ser_s, delay_s

    def __init__(
        self,
        *,
        int delay_kind=DELAY_CONSTANT,
        double base=0.0,
        omegas=None,
        phases=None,
        amplitudes=None,
        times=None,
        delays=None,
        int loss_kind=LOSS_NONE,
        double rate=0.0,
        double mean_burst=1.0,
        rng=None,
        double rate_bps=0.0,
        double queue_bytes=0.0,
        bint keep_order=False,
        double origin=0.0,
        delay_source=None,
        delay_fn=None,
        loss_source=None,
        lost_times=None,
        lost_flags=None,
    ):
        self._init_delay(delay_kind, base, omegas, phases, amplitudes, times, delays, delay_source, delay_fn)
        self._init_loss(loss_kind, rate, mean_burst, rng, loss_source, lost_times, lost_flags)
        self.rate_bps = rate_bps
        self.queue_bytes = queue_bytes
        self.keep_order = keep_order
        self.origin = origin
        self.sent = 0
        self.lost = 0
        self.queue_drops = 0
        self.bytes_sent = 0
        self.busy_until = -INFINITY
        self.last_due = -INFINITY
        self.wait_s = 0.0
        self.ser_s = 0.0
        self.delay_s = 0.0

    cdef int _init_delay(self, int kind, double base, omegas, phases, amplitudes, times, delays, source, fn) except -1:
        empty = np.zeros(1)
        self.delay_kind = kind
        self.base = base
        self.omegas = np.ascontiguousarray(empty if omegas is None else omegas, dtype=np.float64)
        self.phases = np.ascontiguousarray(empty if phases is None else phases, dtype=np.float64)
        self.amplitudes = np.ascontiguousarray(empty if amplitudes is None else amplitudes, dtype=np.float64)
        self.times = np.ascontiguousarray(empty if times is None else times, dtype=np.float64)
        self.delays = np.ascontiguousarray(empty if delays is None else delays, dtype=np.float64)
        if kind == DELAY_SINES and not (self.omegas.shape[0] == self.phases.shape[0] == self.amplitudes.shape[0]):
            raise ValueError("sines: omegas, phases and amplitudes differ in length")
        if kind == DELAY_TRACE and self.times.shape[0] != self.delays.shape[0]:
            raise ValueError("trace: times and delays differ in length")
        self.delay_source = source
        self.delay_fn = fn
        if kind == DELAY_DRAWN and source is None:
            raise ValueError("a drawn delay needs its source")
        if kind == DELAY_CALLABLE and fn is None:
            raise ValueError("a callable delay needs its function")
        self.dn = 0
        self.di = 0
        return 0

    cdef int _init_loss(self, int kind, double rate, double mean_burst, rng, source, lost_times, lost_flags) except -1:
        self.loss_source = source
        self.ln = 0
        self.li = 0
        self.trace_loss = lost_times is not None and lost_flags is not None and bool(np.any(lost_flags))
        self.lost_times = np.ascontiguousarray(np.zeros(1) if lost_times is None else lost_times, dtype=np.float64)
        self.lost_flags = np.ascontiguousarray(np.zeros(1, bool) if lost_flags is None else lost_flags, dtype=np.uint8)
        if self.trace_loss and self.lost_times.shape[0] != self.lost_flags.shape[0]:
            raise ValueError("trace loss: times and flags differ in length")
        if kind == LOSS_DRAWN:
            if source is None:
                raise ValueError("a drawn loss needs its source")
            self.loss_kind = LOSS_DRAWN
        else:
            self.loss_kind = kind if rate > 0.0 else LOSS_NONE
        self.rate = rate
        self.p_bg = 0.0
        self.p_gb = 0.0
        self.bad = False
        if self.loss_kind in (LOSS_BERNOULLI, LOSS_GILBERT):
            if rng is None:
                raise ValueError("a lossy channel needs a random generator")
            self.uniforms = UniformStream(rng)
        if self.loss_kind == LOSS_GILBERT:
            self.p_bg = 1.0 / mean_burst
            self.p_gb = min(1.0, rate * self.p_bg / (1.0 - rate))
            # start in the stationary distribution
            self.bad = self.uniforms.next() < rate
        return 0

    def delay_at(self, double t):
        """The delay function's value at ``t`` [s] (relative to the origin)."""
        return channel_delay(self, t)

    def delay_at_array(self, t):
        """:meth:`delay_at` over an array of times."""
        cdef double[::1] tv = np.ascontiguousarray(t, dtype=np.float64).ravel()
        out = np.empty(tv.shape[0])
        cdef double[::1] ov = out
        cdef Py_ssize_t i
        for i in range(tv.shape[0]):
            ov[i] = channel_delay(self, tv[i])
        return out.reshape(np.shape(t))

    def lost_next(self):
        """Draw whether the next lossy packet is lost (the loss rule alone)."""
        return channel_lost(self)

    def lost_in_trace(self, double t):
        """Whether the trace's own record loses a packet sent at ``t`` (False without one)."""
        return bool(self.trace_loss and trace_lost(self, t - self.origin))

    def transmit(self, double t, double nbytes, bint lossy=True):
        """Arrival time of a packet of ``nbytes`` sent at ``t`` [s], or None when it is lost
        or dropped. ``lossy=False`` exempts it from the loss model (not from the queue)."""
        cdef double a = channel_transmit(self, t, nbytes, lossy)
        return None if a < 0.0 else a


cdef double channel_delay(ChannelCore ch, double t) except? -1.0:
    """``d(t)``: constant, the sum of sines (clipped at 0), a trace interpolated, or the next
    per-packet draw."""
    cdef double d
    cdef Py_ssize_t i
    if ch.delay_kind == DELAY_CONSTANT:
        return ch.base
    if ch.delay_kind == DELAY_DRAWN:
        if ch.di >= ch.dn:
            ch.dbuf = np.ascontiguousarray(ch.delay_source(), dtype=np.float64)
            ch.dn = ch.dbuf.shape[0]
            ch.di = 0
            if ch.dn == 0:
                raise ValueError("a drawn delay's source gave no values")
        d = ch.dbuf[ch.di]
        ch.di += 1
        return d
    if ch.delay_kind == DELAY_CALLABLE:
        d = float(ch.delay_fn(t))
        return d if d > 0.0 else 0.0
    if ch.delay_kind == DELAY_SINES:
        d = ch.base
        for i in range(ch.omegas.shape[0]):
            d += ch.amplitudes[i] * sin(ch.omegas[i] * t + ch.phases[i])
        return d if d > 0.0 else 0.0
    return interp(t, ch.times, ch.delays)


cdef bint channel_lost(ChannelCore ch) except -1:
    """One packet's loss draw: Bernoulli, or the Gilbert-Elliott chain (lost in the bad state)."""
    cdef double u
    cdef bint v
    if ch.loss_kind == LOSS_NONE:
        return False
    if ch.loss_kind == LOSS_DRAWN:
        if ch.li >= ch.ln:
            ch.lbuf = np.ascontiguousarray(ch.loss_source(), dtype=np.uint8)
            ch.ln = ch.lbuf.shape[0]
            ch.li = 0
            if ch.ln == 0:
                raise ValueError("a drawn loss's source gave no values")
        v = ch.lbuf[ch.li] != 0
        ch.li += 1
        return v
    u = ch.uniforms.next()
    if ch.loss_kind == LOSS_BERNOULLI:
        return u < ch.rate
    if ch.bad:
        ch.bad = u >= ch.p_bg
    else:
        ch.bad = u < ch.p_gb
    return ch.bad


cdef bint trace_lost(ChannelCore ch, double t) noexcept:
    """A trace's own record: lost when the newest row at or before ``t`` (the first row
    before it) was a lost probe."""
    cdef Py_ssize_t n = ch.lost_times.shape[0]
    cdef Py_ssize_t lo = 0, hi = n, mid
    while lo < hi:  # the number of rows with time <= t
        mid = (lo + hi) >> 1
        if ch.lost_times[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    return ch.lost_flags[lo - 1 if lo > 0 else 0] != 0


cdef double channel_transmit(ChannelCore ch, double t, double nbytes, bint lossy) except? -2.0:
    """Arrival time of a packet entering at ``t``, or -1 when lost or dropped."""
    cdef double start, ser, depart, d, due
    ch.sent += 1
    ch.bytes_sent += <i64>nbytes
    if lossy and (channel_lost(ch) or (ch.trace_loss and trace_lost(ch, t - ch.origin))):
        ch.lost += 1
        return -1.0
    start = ch.busy_until if ch.busy_until > t else t
    ser = 0.0
    depart = t
    if ch.rate_bps > 0.0:
        if ch.queue_bytes > 0.0 and (start - t) * ch.rate_bps / 8.0 + nbytes > ch.queue_bytes:
            ch.queue_drops += 1
            return -1.0
        ser = nbytes * 8.0 / ch.rate_bps
        depart = start + ser
        ch.busy_until = depart
    else:
        start = t
    d = channel_delay(ch, t - ch.origin)
    due = depart + d
    if ch.keep_order:
        if due < ch.last_due:
            due = ch.last_due
        ch.last_due = due
    ch.wait_s = start - t
    ch.ser_s = ser
    ch.delay_s = d
    return due
