"""Gymnasium: the channel wrapper around any environment, and the two registered environments."""

from __future__ import annotations

import itertools
import math
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium", reason="gymnasium is not installed (pip install 'npcs[gym]')")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import npcs.gym  # noqa: E402  (registers the environments)
from npcs.config import ConfigError, load_config  # noqa: E402
from npcs.control.lqr import axis_lqr_gain  # noqa: E402
from npcs.gym import NetworkChannelWrapper, NetworkedAxisEnv  # noqa: E402
from npcs.sim.offline import simulate  # noqa: E402

ZERO = {"delay": {"kind": "constant", "base_s": 0.0}}


def constant(delay_s: float) -> dict[str, object]:
    return {"delay": {"kind": "constant", "base_s": delay_s}}


def _quiet_check(env: object, **kw: object) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **kw)  # type: ignore[arg-type]
    return [str(w.message) for w in caught]


# ---------------------------------------------------------------------- check_env


@pytest.mark.parametrize("env_id", ["npcs/NetworkedAxis-v0", "npcs/NetworkedUR5-v0"])
def test_registered_environments_pass_check_env(env_id: str) -> None:
    if env_id.endswith("UR5-v0"):
        pytest.importorskip("mujoco", reason="the arm needs MuJoCo (pip install 'npcs[robot]')")
    env = gym.make(env_id, overrides=["sim.duration_s=6"])
    messages = _quiet_check(env.unwrapped)
    # only Gymnasium's advice remains: an unnormalised action range and unbounded observations
    assert all("normalized" in m or "infinity" in m for m in messages), messages
    env.close()


def test_the_wrapper_passes_check_env_around_other_environments() -> None:
    _quiet_check(NetworkChannelWrapper(gym.make("Pendulum-v1"), seed=3), skip_render_check=True)
    lossy = {"loss": {"kind": "bernoulli", "rate": 0.2}}
    cart = NetworkChannelWrapper(
        gym.make("CartPole-v1"), seed=3, initial_action=0, feedback=lossy, age_in_observation=True
    )
    _quiet_check(cart, skip_render_check=True)


# ---------------------------------------------------------------------- the wrapper


def _rollout(
    env: object, actions: list[object], seed: int
) -> tuple[np.ndarray, np.ndarray, list[dict[str, object]]]:
    obs, _ = env.reset(seed=seed)  # type: ignore[attr-defined]
    observations, rewards, infos = [obs], [], []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)  # type: ignore[attr-defined]
        observations.append(obs)
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            break
    return np.array(observations), np.array(rewards), infos


def test_zero_delay_without_loss_is_the_identity() -> None:
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-2, 2, (1,)).astype(np.float32) for _ in range(150)]
    bare = _rollout(gym.make("Pendulum-v1"), actions, seed=5)
    wrapped = _rollout(
        NetworkChannelWrapper(gym.make("Pendulum-v1"), forward=ZERO, feedback=ZERO), actions, seed=5
    )
    np.testing.assert_array_equal(bare[0], wrapped[0])
    np.testing.assert_array_equal(bare[1], wrapped[1])
    assert all(i["observation_age_steps"] == 0 and i["action_age_steps"] == 0 for i in wrapped[2])


def test_constant_delays_age_the_observation_and_the_action() -> None:
    # 40 ms forward and 24 ms back at 8 ms per step: 5 and 3 steps
    env = NetworkChannelWrapper(gym.make("Pendulum-v1"), forward=constant(0.04), feedback=constant(0.024))
    actions = [np.array([0.1 * (k % 7) - 0.3], dtype=np.float32) for k in range(80)]
    _, _, infos = _rollout(env, actions, seed=1)
    late = infos[20:]
    assert {i["action_age_steps"] for i in late} == {5}
    assert {i["observation_age_steps"] for i in late} == {3}
    # the action's way out, the step it is applied in (its observation is taken at its end), the way back
    assert {round(i["rtt_estimate_s"] / 0.008) for i in late} == {5 + 1 + 3}  # type: ignore[operator]
    # before the first action arrives the environment holds the initial action (zeros)
    assert [i["action_age_steps"] for i in infos[:5]] == [-1] * 5
    # the applied actions are the agent's, five steps late: replay them on the bare env
    bare = _rollout(gym.make("Pendulum-v1"), [np.zeros(1, np.float32)] * 5 + actions[:-5], seed=1)
    wrapped = _rollout(
        NetworkChannelWrapper(gym.make("Pendulum-v1"), forward=constant(0.04), feedback=ZERO), actions, seed=1
    )
    np.testing.assert_array_equal(bare[1], wrapped[1])


def test_loss_is_the_configured_rate_and_lost_actions_are_never_applied() -> None:
    lossy = {"loss": {"kind": "bernoulli", "rate": 0.3}, **ZERO}
    env = NetworkChannelWrapper(gym.make("Pendulum-v1"), forward=lossy, feedback=lossy, seed=11)
    actions = [np.zeros(1, np.float32)] * 4000
    env.reset(seed=11)
    ages = []
    for a in actions:
        *_, trunc, info = env.step(a)
        ages.append(info["action_age_steps"])
        if trunc:
            env.reset()
    n, lost = info["feedback_sent"], info["feedback_lost"]
    # within four standard deviations of the Bernoulli rate (the counts restart with each episode)
    assert abs(lost / n - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)
    # a lost action leaves the older one applied: ages of 1 and more appear, as often as losses
    share_late = np.mean(np.array(ages) >= 1)
    assert abs(share_late - 0.3) < 0.05


def test_reordered_observations_never_go_back_in_time(tmp_path: object) -> None:
    from pathlib import Path

    trace = Path(str(tmp_path)) / "falling.csv"
    # a delay falling by 30 ms every 16 ms: later packets overtake earlier ones
    rows = [f"{k * 0.016:.3f},{0.1 - 0.03 * (k % 4):.3f}" for k in range(200)]
    trace.write_text("send_time_s,delay_s\n" + "\n".join(rows) + "\n")
    env = NetworkChannelWrapper(
        gym.make("Pendulum-v1"), forward=ZERO, feedback={"delay": {"kind": "trace", "path": str(trace)}}
    )
    env.reset(seed=2)
    sent_steps = []
    for k in range(190):
        *_, info = env.step(np.zeros(1, np.float32))
        sent_steps.append(k + 1 - info["observation_age_steps"])
    assert all(b >= a for a, b in itertools.pairwise(sent_steps))
    assert len(set(np.diff(sent_steps))) > 2  # jumps: some observations were overtaken and skipped


def test_wrapper_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"^forward\.delay\.kind: "):
        NetworkChannelWrapper(gym.make("Pendulum-v1"), forward={"delay": {"kind": "wobble"}})
    with pytest.raises(ConfigError, match="initial_action"):
        NetworkChannelWrapper(gym.make("CartPole-v1"))


# ---------------------------------------------------------------------- the registered environments


def _lqr_episode(env: NetworkedAxisEnv, seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    gain = axis_lqr_gain(env.cfg.controller.q, env.cfg.controller.r)
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for _ in range(n):
        per_axis = obs[:-1].reshape(env.n_axes, 4)
        u = -((per_axis[:, 0] - per_axis[:, 2]) * gain[0] + (per_axis[:, 1] - per_axis[:, 3]) * gain[1])
        obs, r, term, trunc, _ = env.step(np.repeat(u, env.window))
        observations.append(obs)
        rewards.append(r)
        if term or trunc:
            break
    return np.array(observations), np.array(rewards)


def test_same_seed_same_episode_other_seed_other_episode() -> None:
    env = NetworkedAxisEnv(
        overrides=[
            "sim.duration_s=3",
            "sim.eval_start_s=0",
            "network.forward.loss.kind=bernoulli",
            "network.forward.loss.rate=0.2",
        ]
    )
    a = _lqr_episode(env, 7, 300)
    b = _lqr_episode(env, 7, 300)
    c = _lqr_episode(env, 8, 300)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])


def test_zero_delay_episode_is_the_local_loop() -> None:
    # the agent with the paper's LQR over a zero-delay network is the ideal loop of npcs simulate
    zero = [f"network.{d}.delay.{k}" for d in ("forward", "feedback") for k in ("kind=constant", "base_s=0")]
    overrides = ["sim.duration_s=6", "sim.seed=4", *zero]
    env = NetworkedAxisEnv(overrides=overrides)
    _, rewards = _lqr_episode(env, 4, env.n_steps)
    trace = simulate(load_config(None, overrides)).trace
    ideal_error = (trace["x1_ideal"][1:] - np.interp(trace["t"][1:], trace["t"], trace["r"])) ** 2
    assert len(rewards) == env.n_steps - 0
    np.testing.assert_allclose(-rewards[:-1], ideal_error, rtol=1e-9, atol=1e-15)


def test_the_window_is_applied_by_the_delay_compensator() -> None:
    # 24 ms each way: a packet sent at step k arrives at step k + 3 and its value 3 is applied
    link = [
        f"network.{d}.delay.{k}" for d in ("forward", "feedback") for k in ("kind=constant", "base_s=0.024")
    ]
    env = NetworkedAxisEnv(overrides=["sim.duration_s=2", "sim.eval_start_s=0", *link], window=8)
    env.reset(seed=0)
    for k in range(40):
        action = 0.1 * np.arange(8) + 0.01 * k
        *_, info = env.step(action)
        if k >= 3:  # the packet in use was sent at k - 3
            assert info["applied_input"][0] == pytest.approx(0.1 * 3 + 0.01 * (k - 3))
            assert info["observation_age_s"] == pytest.approx(0.024)


def test_the_arm_environment_has_three_axes() -> None:
    pytest.importorskip("mujoco", reason="the arm needs MuJoCo")
    env = gym.make("npcs/NetworkedUR5-v0", overrides=["sim.duration_s=1", "sim.eval_start_s=0"]).unwrapped
    assert env.observation_space.shape == (13,) and env.action_space.shape == (3,)
    _obs, _ = env.reset(seed=1)
    obs2, r, *_ = env.step(np.zeros(3))
    assert r <= 0 and obs2[-1] >= 0
    with pytest.raises(ConfigError, match="real robot"):
        npcs.gym.NetworkedPlantEnv(overrides=["plant.kind=ur5_rtde"])
