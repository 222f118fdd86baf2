# The compiled offline loop of the axis plant: the same tick as the object engine
# (npcs.sim.objects), calling the same rules, run chunk by chunk so that memory stays bounded
# by the chunk, not by the run.
#
# At every tick k (time k T): the plant samples and sends its state (priority 0); every packet
# due by then is delivered (priority 1): a state packet reaching the controller is answered at
# once and the control packet enters the forward channel, a control packet reaching the plant
# waits; then the plant offers what arrived to the compensator and holds its input (priority 2).

cdef enum:
    EV_STATE = 0
    EV_CONTROL = 1


cdef class AxisEngine:
    """One offline run of the axis plant, advanced by :meth:`run_chunk`."""

    cdef public ControllerCore ctrl
    cdef public CompensatorCore comp
    cdef public ChannelCore forward, feedback
    cdef public MetricsCore metrics
    cdef public ReferenceWindow ref
    cdef public PlantSide side
    cdef public IdealLaw ideal
    cdef public EventHeap heap
    cdef public double dt, limit, divergence, state_size, control_size
    cdef public double x1, x2, xi1, xi2
    cdef public i64 ticks_run, state_delivered, control_delivered, control_bytes, ring_overwritten
    cdef public bint diverged
    cdef public double fwd_in_use
    cdef public int n_axes
    # state packets in flight, by tick: a ring of samples (n_axes, 4) and what they report
    cdef i64 ring_mask
    cdef i64[::1] ring_tick, ring_ans, ring_arr
    cdef double[:, :, ::1] ring_samples
    # control packets in flight: a pool of slots (n_axes, width) with a free list
    cdef i64[::1] pool_answer, pool_start, pool_free
    cdef double[:, :, ::1] pool_values
    cdef Py_ssize_t n_free
    # this tick's arrivals at the plant
    cdef i64[::1] inbox_idx
    cdef double[::1] inbox_sent, inbox_arr
    cdef Py_ssize_t n_inbox

    def __init__(
        self,
        ControllerCore ctrl,
        CompensatorCore comp,
        ChannelCore forward,
        ChannelCore feedback,
        MetricsCore metrics,
        ReferenceWindow ref,
        *,
        double time_step,
        double accel_limit,
        double divergence,
        IdealLaw ideal,
        int state_size,
        int control_size,
        initial_state=(0.0, 0.0),
        i64 ring_ticks=65536,
        int n_axes=1,
    ):
        self.ctrl = ctrl
        self.comp = comp
        self.forward = forward
        self.feedback = feedback
        self.metrics = metrics
        self.ref = ref
        self.side = PlantSide(n_axes)
        self.heap = EventHeap(1024)
        self.dt = time_step
        self.limit = accel_limit
        self.divergence = divergence
        self.ideal = ideal
        self.state_size = state_size
        self.control_size = control_size
        self.x1, self.x2 = (float(v) for v in initial_state)
        self.xi1, self.xi2 = self.x1, self.x2
        self.ticks_run = 0
        self.state_delivered = 0
        self.control_delivered = 0
        self.control_bytes = 0
        self.ring_overwritten = 0
        self.diverged = False
        self.fwd_in_use = NAN
        self.n_axes = n_axes
        n = 1
        while n < ring_ticks:
            n *= 2
        self.ring_mask = n - 1
        self.ring_tick = np.full(n, -1, dtype=np.int64)
        self.ring_ans = np.zeros(n, dtype=np.int64)
        self.ring_arr = np.zeros(n, dtype=np.int64)
        self.ring_samples = np.zeros((n, n_axes, 4))
        self.pool_answer = np.zeros(64, dtype=np.int64)
        self.pool_start = np.zeros(64, dtype=np.int64)
        self.pool_values = np.zeros((64, n_axes, ctrl.width))
        self.pool_free = np.arange(63, -1, -1, dtype=np.int64)
        self.n_free = 64
        self.inbox_idx = np.zeros(64, dtype=np.int64)
        self.inbox_sent = np.zeros(64)
        self.inbox_arr = np.zeros(64)
        self.n_inbox = 0

    def run_chunk(self, i64 k0, i64 k1, noise, coef, theta, rows):
        """Run ticks ``k0 .. k1 - 1`` with their noise (n, 2), step coefficients (n, 6) and
        true parameters (n, 3); write one trace row per tick into ``rows``. Returns the
        number of ticks run (fewer when the run diverged)."""
        cdef double[:, ::1] nz = np.ascontiguousarray(noise, dtype=np.float64)
        cdef double[:, ::1] cf = np.ascontiguousarray(coef, dtype=np.float64)
        cdef double[:, ::1] th = np.ascontiguousarray(theta, dtype=np.float64)
        cdef double[:, ::1] rv = rows
        cdef i64 k
        if k1 - k0 > nz.shape[0] or k1 - k0 > cf.shape[0] or k1 - k0 > th.shape[0] or k1 - k0 > rv.shape[0]:
            raise ValueError("a chunk's tables are shorter than the chunk")
        for k in range(k0, k1):
            axis_tick(self, k, &nz[k - k0, 0], &cf[k - k0, 0], &th[k - k0, 0], &rv[k - k0, 0])
            self.ticks_run = k + 1
            if self.diverged:
                break
        return self.ticks_run - k0


cdef Py_ssize_t pool_take(AxisEngine e) except -1:
    cdef Py_ssize_t n, i
    if e.n_free == 0:
        n = e.pool_answer.shape[0]
        pa = np.zeros(2 * n, dtype=np.int64)
        ps = np.zeros(2 * n, dtype=np.int64)
        pv = np.zeros((2 * n, e.n_axes, e.ctrl.width))
        pa[:n] = e.pool_answer
        ps[:n] = e.pool_start
        pv[:n] = e.pool_values
        e.pool_answer = pa
        e.pool_start = ps
        e.pool_values = pv
        free = np.zeros(2 * n, dtype=np.int64)  # room for every slot, once all are given back
        free[:n] = np.arange(2 * n - 1, n - 1, -1, dtype=np.int64)
        e.pool_free = free
        e.n_free = n
    e.n_free -= 1
    return e.pool_free[e.n_free]


cdef inline void pool_give(AxisEngine e, Py_ssize_t i) noexcept:
    e.pool_free[e.n_free] = i
    e.n_free += 1


cdef int inbox_add(AxisEngine e, i64 idx, double t_sent, double t_arr) except -1:
    cdef Py_ssize_t n = e.inbox_idx.shape[0]
    if e.n_inbox >= n:
        a = np.zeros(2 * n, dtype=np.int64)
        b = np.zeros(2 * n)
        c = np.zeros(2 * n)
        a[:n] = e.inbox_idx
        b[:n] = e.inbox_sent
        c[:n] = e.inbox_arr
        e.inbox_idx = a
        e.inbox_sent = b
        e.inbox_arr = c
    e.inbox_idx[e.n_inbox] = idx
    e.inbox_sent[e.n_inbox] = t_sent
    e.inbox_arr[e.n_inbox] = t_arr
    e.n_inbox += 1
    return 0


cdef int deliver_state(AxisEngine e, i64 m, double t_ev) except -1:
    """A state packet reaches the controller: answer it, and send the control packet on."""
    cdef i64 slot = m & e.ring_mask
    cdef Py_ssize_t p
    cdef int j, ax
    cdef double arr
    e.state_delivered += 1
    if e.ring_tick[slot] != m:
        e.ring_overwritten += 1  # in flight longer than the ring holds: lost
        return 0
    if not ctrl_on_state(e.ctrl, m, e.ring_samples[slot], e.ring_ans[slot], e.ring_arr[slot], e.ref):
        return 0
    e.control_bytes += <i64>e.control_size
    p = pool_take(e)
    e.pool_answer[p] = m
    e.pool_start[p] = e.ctrl.s
    for ax in range(e.n_axes):
        for j in range(e.ctrl.width):
            e.pool_values[p, ax, j] = e.ctrl.ov[ax, j]
    arr = channel_transmit(e.forward, t_ev, e.control_size, True)
    if arr >= 0.0:
        heap_push(e.heap, arr, 1, EV_CONTROL, p, t_ev)
    else:
        pool_give(e, p)
    return 0


cdef double send_state(AxisEngine e, i64 k, double t, double* y) except? -2.0:
    """Step 1 of tick ``k``: the measured state ``y`` (n_axes, 2) into the feedback channel;
    the packet's delay, NaN when it is lost."""
    cdef i64 slot = k & e.ring_mask
    cdef double arrival
    e.ring_tick[slot] = k  # a packet in flight for longer than the ring loses its slot
    plant_samples(e.side, y, 2, &e.ring_samples[slot, 0, 0])
    e.ring_ans[slot] = e.comp.c_answer if e.comp.has_newest else -1
    e.ring_arr[slot] = e.comp.c_arrival if e.comp.has_newest else -1
    arrival = channel_transmit(e.feedback, t, e.state_size, True)
    if arrival < 0.0:
        return NAN
    heap_push(e.heap, arrival, 1, EV_STATE, k, t)
    return arrival - t


cdef int deliver_due(AxisEngine e, i64 k, double t) except -1:
    """Steps 2 and 3 up to the input: every arrival due by ``t`` (state packets answered,
    control packets into the inbox), then the inbox offered to the compensator."""
    cdef double t_ev, t_sent
    cdef i64 kind, idx
    cdef Py_ssize_t i, p
    while e.heap.size > 0 and e.heap.t[0] <= t:
        heap_pop(e.heap)
        i = e.heap.size
        t_ev = e.heap.t[i]
        kind = e.heap.key[i, 2]
        idx = e.heap.key[i, 3]
        t_sent = e.heap.t_sent[i]
        if kind == EV_STATE:
            deliver_state(e, idx, t_ev)
        else:
            e.control_delivered += 1
            inbox_add(e, idx, t_sent, t_ev)
    for i in range(e.n_inbox):
        p = e.inbox_idx[i]
        if comp_receive(e.comp, e.pool_answer[p], e.pool_start[p], e.pool_values[p], k):
            e.fwd_in_use = e.inbox_arr[i] - e.inbox_sent[i]
        pool_give(e, p)
    e.n_inbox = 0
    return 0


cdef void tail_columns(AxisEngine e, double fb_delay, double* row) noexcept:
    """The trace row's last four columns: RTT estimate, forward delay of the packet in use,
    this tick's feedback delay, the answer tick in use."""
    row[0] = e.ctrl.rtt_ticks * e.dt
    row[1] = e.fwd_in_use
    row[2] = fb_delay
    row[3] = e.comp.c_answer if e.comp.has_newest else -1


cdef int axis_tick(AxisEngine e, i64 k, double* noise, double* coef, double* theta, double* row) except -1:
    cdef double t = k * e.dt
    cdef double y[2]
    cdef double yi[2]
    cdef double fb_delay, u, ui, r1
    # 1. sample and send the state
    y[0] = e.x1 + noise[0]
    y[1] = e.x2 + noise[1]
    fb_delay = send_state(e, k, t, y)
    # 2. everything that arrives by now, 3. apply
    deliver_due(e, k, t)
    comp_input(e.comp, k, &y[1])
    u = e.comp.uv[0]
    # the ideal twin, on the same noise
    yi[0] = e.xi1 + noise[0]
    yi[1] = e.xi2 + noise[1]
    e.ideal.compute(k, yi, 2, e.ref, &ui)
    e.ref.ensure(k, k + 1)
    r1 = e.ref.tv[0, k - e.ref.base, 0]
    # the trace row
    row[0] = t
    row[1] = e.x1
    row[2] = e.x2
    row[3] = e.xi1
    row[4] = e.xi2
    row[5] = y[0]
    row[6] = y[1]
    row[7] = r1
    row[8] = u
    row[9] = ui
    row[10] = theta[0]
    row[11] = theta[1]
    row[12] = theta[2]
    row[13] = e.ctrl.th[0, 0]
    row[14] = e.ctrl.th[0, 1]
    row[15] = e.ctrl.th[0, 2]
    tail_columns(e, fb_delay, &row[16])
    metrics_add(e.metrics, row)
    # step both plants
    axis_step(&e.x1, &e.x2, coef[0], coef[1], coef[2], coef[3], coef[4], coef[5], u)
    axis_step(&e.xi1, &e.xi2, coef[0], coef[1], coef[2], coef[3], coef[4], coef[5], ui)
    plant_applied(e.side, e.comp, y, 2, &e.comp.uv[0], False)
    e.ideal.applied(yi, 2, &ui)
    if not fabs(row[1] - row[3]) <= e.divergence:  # NaN counts as diverged
        e.diverged = True
    return 0
