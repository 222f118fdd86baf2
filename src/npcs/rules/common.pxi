# Shared pieces of the compiled rules: C imports, small helpers, blocked uniform draws.

from libc.math cimport INFINITY, NAN, exp, expm1, fabs, floor, isfinite, log, sin, sqrt
from posix.time cimport CLOCK_MONOTONIC, clock_gettime, timespec
from libc.stdint cimport int64_t

cimport numpy as cnp

import numpy as np

cnp.import_array()

ctypedef int64_t i64


cdef inline double clamp_limit(double u, double lim) noexcept nogil:
    """``max(-lim, min(lim, u))``."""
    if u > lim:
        return lim
    if u < -lim:
        return -lim
    return u


cdef class UniformStream:
    """Uniform draws on [0, 1) from a numpy Generator, fetched in blocks.

    PCG64 gives the same numbers whatever the block size, so a stream read one by one
    (a real-time node that runs for hours) equals one long draw (a whole offline run).
    """

    cdef object rng
    cdef double[::1] buf
    cdef Py_ssize_t i, n, block
    cdef public i64 used

    def __init__(self, rng, Py_ssize_t block=4096):
        if block < 1:
            raise ValueError("block must be >= 1")
        self.rng = rng
        self.block = block
        self.i = 0
        self.n = 0
        self.used = 0

    cdef int refill(self) except -1:
        self.buf = np.ascontiguousarray(self.rng.random(self.block), dtype=np.float64)
        self.n = self.buf.shape[0]
        self.i = 0
        return 0

    cdef double next(self) except? -1.0:
        if self.i >= self.n:
            self.refill()
        cdef double v = self.buf[self.i]
        self.i += 1
        self.used += 1
        return v

    def draw(self):
        """The next uniform."""
        return self.next()
