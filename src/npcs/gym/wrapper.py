"""Any Gymnasium environment behind npcs's network channels.

Gymnasium's own ``DelayObservation`` delays by a fixed number of steps. Here each step lasts
``step_s`` of network time; the agent's action is sent on the forward channel at the start
of the step, the environment's observation on the feedback channel at its end, each with the
channel's delay function, loss and (where the delay falls fast enough) reordering. The
environment applies, each step, the newest action (by the step it was sent in) that has
arrived by then, holding it until a newer one arrives; the agent sees the newest observation
that has arrived. With zero delay and no loss the wrapper is the identity.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium
import numpy as np
from gymnasium import spaces

from ..config import ChannelConfig, ConfigError
from ..network.channel import make_channel
from .flight import InFlight

__all__ = ["NetworkChannelWrapper", "channel_config"]


def channel_config(value: ChannelConfig | Mapping[str, Any] | None, name: str) -> ChannelConfig:
    """A :class:`ChannelConfig` from itself, a mapping (TOML-like, validated) or None (defaults)."""
    if value is None:
        return ChannelConfig()
    if isinstance(value, ChannelConfig):
        return value
    from pydantic import ValidationError

    from ..config import _format_error

    try:
        return ChannelConfig.model_validate(dict(value))
    except ValidationError as err:
        raise ConfigError(_format_error(err, f"{name}.", root=ChannelConfig)) from None


def _nbytes(x: Any) -> int:
    return max(1, int(np.asarray(x).nbytes))


class NetworkChannelWrapper(gymnasium.Wrapper[Any, Any, Any, Any], gymnasium.utils.RecordConstructorArgs):
    """Observations over the feedback channel, actions over the forward channel.

    Parameters
    ----------
    env : gymnasium.Env
    forward, feedback : ChannelConfig or mapping, optional
        The channels (as ``network.forward``/``network.feedback`` of a config: delay kind and
        parameters, loss, rate). Default: the paper's sum of sines, 125 ms +- 100 ms.
    seed : int, optional
        Seeds the channels (delay phases, losses); ``reset(seed=...)`` reseeds them and the
        environment. The same seed gives the same episode.
    step_s : float
        Network time per step [s] (default 8 ms, the UR's RTDE period).
    initial_action : optional
        What the environment applies before the first action arrives (default: zeros for a
        Box action space; required for other spaces).
    age_in_observation : bool
        Append the observation's age [s] to a Box observation (the space grows by one).

    Notes
    -----
    ``info`` carries ``observation_age_s`` and ``observation_age_steps`` (how old the
    delivered observation is), ``observation_delivered`` (a new one arrived this step),
    ``action_age_steps`` (steps since the applied action was sent; -1 before the first),
    ``rtt_estimate_s`` (arrival of the delivered observation minus the send time of the action
    the environment was applying when it was taken, as the paper's plant reports; None until
    one is known) and the packets ``sent``/``lost`` each way.
    """

    def __init__(
        self,
        env: gymnasium.Env[Any, Any],
        *,
        forward: ChannelConfig | Mapping[str, Any] | None = None,
        feedback: ChannelConfig | Mapping[str, Any] | None = None,
        seed: int | None = None,
        step_s: float = 0.008,
        initial_action: Any = None,
        age_in_observation: bool = False,
    ) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(
            self, forward=forward, feedback=feedback, seed=seed, step_s=step_s,
            initial_action=initial_action, age_in_observation=age_in_observation,
        )  # fmt: skip
        gymnasium.Wrapper.__init__(self, env)
        if not step_s > 0:
            raise ConfigError(f"step_s: must be positive (got {step_s!r})")
        self.forward_config = channel_config(forward, "forward")
        self.feedback_config = channel_config(feedback, "feedback")
        self.step_s = float(step_s)
        if initial_action is None:
            if not isinstance(env.action_space, spaces.Box):
                raise ConfigError("initial_action: needed for a non-Box action space")
            initial_action = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
        if not env.action_space.contains(initial_action):
            raise ConfigError("initial_action: not in the action space")
        self.initial_action = initial_action
        self.age_in_observation = age_in_observation
        if age_in_observation:
            box = env.observation_space
            if not isinstance(box, spaces.Box):
                raise ConfigError("age_in_observation: needs a Box observation space")
            low = np.append(box.low.ravel(), 0.0).astype(box.dtype)
            high = np.append(box.high.ravel(), np.inf).astype(box.dtype)
            self.observation_space = spaces.Box(low, high, dtype=box.dtype)
        self._seeds = np.random.SeedSequence(seed)
        self._reset_state()

    def _reset_state(self) -> None:
        self.k = 0
        self._applied: tuple[int, Any] = (-1, self.initial_action)
        self._delivered: tuple[int, Any, int, float] | None = None
        self._rtt: float | None = None

    def _channels(self, seeds: np.random.SeedSequence) -> None:
        fwd_delay, fwd_loss, fb_delay, fb_loss = (np.random.default_rng(s) for s in seeds.spawn(4))
        self.forward = InFlight(make_channel(self.forward_config, fwd_delay, fwd_loss))
        self.feedback = InFlight(make_channel(self.feedback_config, fb_delay, fb_loss))

    def _observe(self, obs: Any, age_s: float) -> Any:
        """What the agent gets: a copy (an observation may be handed out again while no newer
        one arrives), with its age appended if asked."""
        if not self.age_in_observation:
            return copy.deepcopy(obs)
        dtype = self.observation_space.dtype
        return np.append(np.asarray(obs, dtype=dtype).ravel(), np.asarray(age_s, dtype=dtype))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is not None:
            self._seeds = np.random.SeedSequence(seed)
        episode = self._seeds.spawn(1)[0]
        self._channels(episode)
        obs, info = self.env.reset(seed=seed, options=options)
        self._reset_state()
        # the start is known at both ends: the first observation needs no transport
        self._delivered = (0, obs, -1, 0.0)
        return self._observe(obs, 0.0), {**info, **self._info(delivered=True)}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        k, dt = self.k, self.step_s
        t = k * dt
        self.forward.send(t, _nbytes(action), k, action)
        for _, sent, act in self.forward.arrived(t):
            if sent > self._applied[0]:  # the newest by send step; a late, older one is dropped
                self._applied = (sent, act)
        applied_step, applied = self._applied
        obs, reward, terminated, truncated, info = self.env.step(applied)
        self.k = k + 1
        t_next = self.k * dt
        self.feedback.send(t_next, _nbytes(obs), self.k, (obs, applied_step))
        delivered = False
        for arrival, sent, (o, used) in self.feedback.arrived(t_next):
            if self._delivered is None or sent > self._delivered[0]:
                self._delivered = (sent, o, used, arrival)
                delivered = True
                if used >= 0:
                    self._rtt = arrival - used * dt
        assert self._delivered is not None
        sent, o, _, _ = self._delivered
        age = t_next - sent * dt
        return (
            self._observe(o, age),
            reward,
            terminated,
            truncated,
            {**info, **self._info(delivered=delivered)},
        )

    def _info(self, *, delivered: bool) -> dict[str, Any]:
        sent = self._delivered[0] if self._delivered is not None else 0
        age_steps = self.k - sent
        return {
            "observation_age_s": age_steps * self.step_s,
            "observation_age_steps": age_steps,
            "observation_delivered": delivered,
            "action_age_steps": self.k - 1 - self._applied[0] if self._applied[0] >= 0 else -1,
            "rtt_estimate_s": self._rtt,
            "forward_sent": self.forward.sent,
            "forward_lost": self.forward.lost,
            "feedback_sent": self.feedback.sent,
            "feedback_lost": self.feedback.lost,
        }
