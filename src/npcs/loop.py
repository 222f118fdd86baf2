"""The plant's side of one tick, as every Python runner runs it: the object engine and the
real-time plant node differ only in their clock and transport.

1. :meth:`PlantTick.sample`: measure, and build the state packet (the measured state, the
   velocity measured and the input applied the tick before, and which control packet is in
   use and when it arrived);
2. :meth:`PlantTick.offer`: every control packet that has arrived, to the compensator;
3. :meth:`PlantTick.apply`: hold the compensator's input over the tick, step the ideal twin on
   the same noise under the same controller without the network (:class:`npcs.rules.IdealLaw`),
   and remember what both applied.

The compiled offline loop (:class:`npcs.rules.AxisEngine`, :class:`npcs.rules.ArmEngine`)
runs the same rules in the same order for the axis plant and the simulated arm; the tests hold
the engines to the same trace.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .control.compensator import DelayCompensator
from .network.wire import ControlPacket, StatePacket
from .plants import Plant
from .rules import IdealLaw, PlantSide, ReferenceWindow

__all__ = ["PlantTick", "TickOutcome"]

FloatArray = NDArray[np.float64]


@dataclass
class TickOutcome:
    """What one tick did (per axis): true, ideal and measured states, the reference, the
    inputs held by the plant and by its ideal twin, and the true parameters."""

    x: FloatArray
    xi: FloatArray
    y: FloatArray
    r: FloatArray
    u: FloatArray
    ui: FloatArray
    theta: FloatArray
    diverged: bool


class PlantTick:
    """The plant, its ideal twin and the compensator, ticked together.

    Parameters
    ----------
    plant, ideal : Plant
    comp : DelayCompensator
    reference : ReferenceWindow
    ideal_law : IdealLaw
        The ideal loop's controller (its clamp is the plant's acceleration limit).
    divergence : float
        |x1 - x1_ideal| beyond this (or not finite) ends the run [m].
    """

    def __init__(
        self,
        plant: Plant,
        ideal: Plant,
        comp: DelayCompensator,
        reference: ReferenceWindow,
        ideal_law: IdealLaw,
        divergence: float,
    ) -> None:
        self.plant, self.ideal, self.comp = plant, ideal, comp
        self.reference = reference
        self.ideal_law = ideal_law
        self.divergence = float(divergence)
        self.side = PlantSide(plant.n_axes)
        self._y = np.zeros((plant.n_axes, 2))

    def sample(self, k: int) -> StatePacket:
        """Measure at tick ``k`` and build the state packet to send."""
        y = self.plant.measure(k)
        self._y = y
        comp = self.comp
        return StatePacket(k, self.side.samples(y), comp.in_use_answer, comp.in_use_arrival, self.side.flags)

    def offer(self, packet: ControlPacket, k: int) -> bool:
        """A control packet that arrived by tick ``k``; True when it became the one in use."""
        return bool(self.comp.receive(packet, k))

    def apply(self, k: int) -> TickOutcome:
        """Hold the compensator's input over tick ``k`` (and the ideal's law over its twin)."""
        plant, ideal, comp, y = self.plant, self.ideal, self.comp, self._y
        u = comp.input_for(k, y[:, 1])
        x, xi = plant.state, ideal.state
        yi = ideal.measure(k)
        ui = self.ideal_law.inputs(k, yi, self.reference)
        ref_k = self.reference.at_ticks(k, k + 1)[:, 0, :]
        theta = plant.theta_at(k)
        plant.step(k, u)
        ideal.step(k, ui)
        self.ideal_law.record_applied(yi, ui)
        # a plant with limits may apply its own brake instead of u; it reports what it applied
        self.side.applied(comp, y, plant.applied, bool(plant.braking))
        diverged = not np.abs(x[:, 0] - xi[:, 0]).max() <= self.divergence  # NaN counts as diverged
        return TickOutcome(x, xi, y, ref_k[:, 0], u, ui, theta, diverged)
