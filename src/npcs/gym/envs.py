"""``npcs/NetworkedAxis-v0`` and ``npcs/NetworkedUR5-v0``: the agent is the remote controller.

Each step is one plant tick (``sim.time_step_s``, 8 ms). The agent's action is a control
packet: ``window`` accelerations per axis for the ticks from the one it is sent in on, as
npcs's controller sends (``window = 1``: one value, held). It travels the forward channel
and the plant's delay compensator applies, each tick, the value of the newest packet for that
tick (holding the last past its end). The plant's state packet (measured position and
velocity per axis) travels the feedback channel; the observation is the newest delivered
one, with the reference at its tick and its age.

Observation, per axis then the age: ``[y_pos, y_vel, r_pos, r_vel] * n_axes + [age_s]``
[m, m/s, m, m/s, s], float64 as the plant's own numbers (so a zero-delay episode reproduces
the local loop exactly). Action: ``window`` accelerations per axis [m/s^2] within
``plant.accel_limit_mps2``. Reward: minus the squared distance of the true position to the reference, summed
over the axes [m^2]. The episode ends (terminated) when that distance exceeds
``sim.divergence_m``, and is truncated after ``sim.duration_s``. Same seed, same episode:
the seed is the run's ``sim.seed`` (sensor noise, delay phases, losses).
"""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from ..config import Config, ConfigError, load_config
from ..control.compensator import DelayCompensator
from ..network.channel import channel_streams, make_channel
from ..network.wire import ControlPacket, control_packet_size, state_packet_size
from ..plants import make_plants
from .flight import InFlight

__all__ = ["NetworkedPlantEnv", "NetworkedAxisEnv", "NetworkedUR5Env"]


class NetworkedPlantEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """A plant across npcs's channels, controlled by the agent.

    Parameters
    ----------
    config : Config or str or path, optional
        The run's config (a TOML path, or defaults); ``overrides`` apply on top, as ``--set``.
    overrides : list of str
        ``KEY=VALUE`` overrides, e.g. ``["network.forward.loss.kind=bernoulli", ...]``.
    window : int
        Control values per packet (the action is ``window`` values per axis).
    """

    metadata = {"render_modes": []}  # noqa: RUF012 - Gymnasium's Env declares it so
    plant_kind: str | None = None
    """The plant this class stands for (None: the config's)."""

    def __init__(
        self, config: Config | str | None = None, *, overrides: list[str] | None = None, window: int = 1
    ) -> None:
        if isinstance(config, Config):
            if overrides:
                raise ConfigError("overrides: give them with a config path, or apply them to the Config")
            cfg = config
        else:
            kind = [f"plant.kind={self.plant_kind}"] if self.plant_kind is not None else []
            cfg = load_config(config, [*kind, *(overrides or [])])
        if self.plant_kind is not None and cfg.plant.kind != self.plant_kind:
            raise ConfigError(
                f"plant.kind: {type(self).__name__} is the {self.plant_kind!r} plant, not {cfg.plant.kind!r}"
            )
        if cfg.plant.kind == "ur5_rtde":
            raise ConfigError("plant.kind: the environments simulate their plant; 'ur5_rtde' is a real robot")
        self.cfg = cfg
        if not 1 <= window <= 1024:
            raise ConfigError(f"window: must be 1 .. 1024 (got {window})")
        self.window = int(window)
        plant, _, _reference = make_plants(self.cfg, 1)
        self.n_axes = int(plant.n_axes)
        self._close_plant(plant)
        self.dt = self.cfg.sim.time_step_s
        self.n_steps = self.cfg.n_ticks
        lim = float(self.cfg.plant.accel_limit_mps2)
        self.action_space = spaces.Box(-lim, lim, shape=(self.n_axes * self.window,), dtype=np.float64)
        n_obs = 4 * self.n_axes + 1
        high = np.full(n_obs, np.inf)
        low = -high
        low[-1] = 0.0
        self.observation_space = spaces.Box(low, high, dtype=np.float64)
        self._state_bytes = state_packet_size(self.n_axes)
        self._control_bytes = control_packet_size(self.n_axes, self.window)
        self._plant: Any = None

    @staticmethod
    def _close_plant(plant: Any) -> None:
        close = getattr(plant, "close", None)
        if close is not None:
            close()

    # ------------------------------------------------------------------ gymnasium

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**63 - 1))
        cfg = self.cfg.model_copy(update={"sim": self.cfg.sim.model_copy(update={"seed": seed})})
        if self._plant is not None:
            self._close_plant(self._plant)
        self._plant, _, self.reference = make_plants(cfg, self.n_steps + 1)
        self.forward = InFlight(make_channel(cfg.network.forward, *channel_streams(cfg, "forward")))
        self.feedback = InFlight(make_channel(cfg.network.feedback, *channel_streams(cfg, "feedback")))
        self.compensator = DelayCompensator(
            self.n_axes,
            accel_limit=cfg.plant.accel_limit_mps2,
            brake_timeout_ticks=None
            if cfg.compensator.brake_timeout_s is None
            else round(cfg.compensator.brake_timeout_s / self.dt),
            brake_gain=cfg.compensator.brake_gain_per_s,
        )
        self.k = 0
        y = self._y = self._plant.measure(0)
        self._newest = (0, y)  # the start is known at both ends
        return self._observation(self._newest, 0), self._info(0, delivered=True)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        k, dt = self.k, self.dt
        values = np.asarray(action, dtype=float).reshape(self.n_axes, self.window)
        if not np.all(np.isfinite(values)):
            raise ValueError("action: not finite")
        packet = ControlPacket(answer_tick=k, start_tick=k, values=values, seq=k)
        self.forward.send(k * dt, self._control_bytes, k, packet)
        for _, _, pkt in self.forward.arrived(k * dt):
            self.compensator.receive(pkt, k)
        plant = self._plant
        u = self.compensator.input_for(k, self._y[:, 1])
        plant.step(k, u)
        self.k = k + 1
        y = self._y = plant.measure(self.k)
        self.feedback.send(self.k * dt, self._state_bytes, self.k, y)
        delivered = False
        for _, sent, meas in self.feedback.arrived(self.k * dt):
            if sent > self._newest[0]:
                self._newest = (sent, meas)
                delivered = True
        r = self.reference.at([self.k * dt])[:, 0, 0]
        error = plant.state[:, 0] - r
        cost = float(error @ error)
        terminated = math.sqrt(cost) > self.cfg.sim.divergence_m
        truncated = self.k >= self.n_steps and not terminated
        obs = self._observation(self._newest, self.k)
        info = self._info(self.k, delivered=delivered)
        info["applied_input"] = u.copy()
        return obs, -cost, terminated, truncated, info

    def close(self) -> None:
        if self._plant is not None:
            self._close_plant(self._plant)
            self._plant = None

    # ------------------------------------------------------------------ parts

    def _observation(self, newest: tuple[int, np.ndarray], now: int) -> np.ndarray:
        tick, y = newest
        ref = self.reference.at([tick * self.dt])[:, 0, :2]  # position and velocity
        per_axis = np.concatenate([np.asarray(y, dtype=float), ref], axis=1).ravel()
        return np.append(per_axis, (now - tick) * self.dt)

    def _info(self, now: int, *, delivered: bool) -> dict[str, Any]:
        return {
            "observation_age_s": (now - self._newest[0]) * self.dt,
            "observation_delivered": delivered,
            "state_packets_sent": self.feedback.sent,
            "state_packets_lost": self.feedback.lost,
            "control_packets_sent": self.forward.sent,
            "control_packets_lost": self.forward.lost,
        }


class NetworkedAxisEnv(NetworkedPlantEnv):
    """``npcs/NetworkedAxis-v0``: the paper's one-axis plant (``plant.kind = "axis"``)."""

    plant_kind = "axis"


class NetworkedUR5Env(NetworkedPlantEnv):
    """``npcs/NetworkedUR5-v0``: the UR arm in MuJoCo (``plant.kind = "ur5"``; ``plant.ur.model``
    picks another UR), three Cartesian axes."""

    plant_kind = "ur5"
