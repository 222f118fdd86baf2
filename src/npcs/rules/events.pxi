# The discrete-event order of the offline runners: a binary heap of (time, priority, sequence).


cdef class EventHeap:
    """Events ordered by (time, priority, sequence number); each carries a kind, an index
    and the time its packet was sent. The sequence number makes the order total, so a seed
    gives the same trace whatever the heap's layout."""

    cdef double[::1] t
    cdef double[::1] t_sent
    cdef i64[:, ::1] key  # prio, seq, kind, idx
    cdef public Py_ssize_t size
    cdef public i64 next_seq

    def __init__(self, Py_ssize_t capacity=1024):
        capacity = max(capacity, 16)
        self.t = np.empty(capacity)
        self.t_sent = np.empty(capacity)
        self.key = np.empty((capacity, 4), dtype=np.int64)
        self.size = 0
        self.next_seq = 0

    def push(self, double t, int prio, int kind, i64 idx, double t_sent):
        heap_push(self, t, prio, kind, idx, t_sent)

    def top_time(self):
        """The earliest event's time, or None when empty."""
        return self.t[0] if self.size else None

    def pop(self):
        """Remove the earliest event: (time, kind, idx, t_sent)."""
        if self.size == 0:
            raise IndexError("pop from an empty event heap")
        heap_pop(self)
        cdef Py_ssize_t i = self.size
        return self.t[i], int(self.key[i, 2]), int(self.key[i, 3]), self.t_sent[i]


cdef inline bint heap_less(EventHeap h, Py_ssize_t i, Py_ssize_t j) noexcept:
    if h.t[i] != h.t[j]:
        return h.t[i] < h.t[j]
    return h.key[i, 0] < h.key[j, 0] or (h.key[i, 0] == h.key[j, 0] and h.key[i, 1] < h.key[j, 1])


cdef inline void heap_swap(EventHeap h, Py_ssize_t i, Py_ssize_t j) noexcept:
    cdef double x = h.t[i]
    cdef int c
    cdef i64 y
    h.t[i] = h.t[j]
    h.t[j] = x
    x = h.t_sent[i]
    h.t_sent[i] = h.t_sent[j]
    h.t_sent[j] = x
    for c in range(4):
        y = h.key[i, c]
        h.key[i, c] = h.key[j, c]
        h.key[j, c] = y


cdef int heap_grow(EventHeap h) except -1:
    cdef Py_ssize_t n = h.t.shape[0]
    t = np.empty(2 * n)
    ts = np.empty(2 * n)
    key = np.empty((2 * n, 4), dtype=np.int64)
    t[:n] = h.t
    ts[:n] = h.t_sent
    key[:n] = h.key
    h.t = t
    h.t_sent = ts
    h.key = key
    return 0


cdef int heap_push(EventHeap h, double t, int prio, int kind, i64 idx, double t_sent) except -1:
    cdef Py_ssize_t i, parent
    if h.size >= h.t.shape[0]:
        heap_grow(h)
    i = h.size
    h.t[i] = t
    h.t_sent[i] = t_sent
    h.key[i, 0] = prio
    h.key[i, 1] = h.next_seq
    h.key[i, 2] = kind
    h.key[i, 3] = idx
    h.next_seq += 1
    h.size += 1
    while i > 0:
        parent = (i - 1) >> 1
        if heap_less(h, i, parent):
            heap_swap(h, i, parent)
            i = parent
        else:
            break
    return 0


cdef void heap_pop(EventHeap h) noexcept:
    """Move the earliest event to slot ``size - 1`` and shrink the heap by one."""
    cdef Py_ssize_t last = h.size - 1
    cdef Py_ssize_t i = 0
    cdef Py_ssize_t left, right, child
    heap_swap(h, 0, last)
    while True:
        left = 2 * i + 1
        if left >= last:
            break
        child = left
        right = left + 1
        if right < last and heap_less(h, right, left):
            child = right
        if heap_less(h, child, i):
            heap_swap(h, i, child)
            i = child
        else:
            break
    h.size = last
