"""Gymnasium environments and a wrapper that put npcs's network channels in the loop.

``pip install 'npcs[gym]'``. Importing this package registers two environments, in which the
agent is the remote controller of a plant across npcs's channels:

- ``npcs/NetworkedAxis-v0``: the paper's one-axis plant;
- ``npcs/NetworkedUR5-v0``: the UR arm in MuJoCo, three Cartesian axes (needs ``[robot]``).

and :class:`NetworkChannelWrapper` puts the channels between any Gymnasium environment and its
agent: observations travel the feedback channel, actions the forward channel, with the delay
functions, loss and reordering of a :class:`~npcs.config.ChannelConfig`. See docs/gym.md.

>>> import gymnasium as gym
>>> import npcs.gym  # registers the environments
>>> env = gym.make("npcs/NetworkedAxis-v0")
"""

from __future__ import annotations

import gymnasium

from .envs import NetworkedAxisEnv, NetworkedPlantEnv, NetworkedUR5Env
from .wrapper import NetworkChannelWrapper

__all__ = [
    "NetworkChannelWrapper",
    "NetworkedPlantEnv",
    "NetworkedAxisEnv",
    "NetworkedUR5Env",
    "register_envs",
]


def register_envs() -> None:
    """Register ``npcs/NetworkedAxis-v0`` and ``npcs/NetworkedUR5-v0`` (done on import)."""
    for name, cls in (("NetworkedAxis-v0", "NetworkedAxisEnv"), ("NetworkedUR5-v0", "NetworkedUR5Env")):
        env_id = f"npcs/{name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"npcs.gym.envs:{cls}")


register_envs()
