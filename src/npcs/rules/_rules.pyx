# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
# cython: initializedcheck=False, nonecheck=False, embedsignature=True
"""The rules of the loop, each written once and compiled: every runner drives these.

Channel (delay, loss, rate and queue), delay compensator, control unit (RTT, estimator,
window, inputs already sent, predictor and LQR), the plant's side of a tick, the axis plant
and the ideal law, metric accumulation, the event heap and the compiled offline loop of the
axis plant. See the ``.pxi`` files beside this one, one per rule; ``npcs.rules`` loads the
built module and rebuilds it when any of them changed.
"""

include "_hash.pxi"
include "common.pxi"
include "channel.pxi"
include "compensator.pxi"
include "estimator.pxi"
include "predictor.pxi"
include "controller.pxi"
include "plant.pxi"
include "metrics.pxi"
include "events.pxi"
include "offline.pxi"
include "arm.pxi"
