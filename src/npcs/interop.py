"""A run and the axis loop in other tools' types: pandas and python-control.

* :func:`to_pandas`: a run's trace as a DataFrame indexed by time (``t`` [s]).
* :func:`to_control`: a run as ``control.TimeResponseData``: the plant's true state as states
  and its outputs as outputs, the applied input(s) and the (first output's) reference as
  inputs.
* :func:`plant_statespace`: the axis plant (its parameters those at t = 0) or an lti plant as
  ``control.StateSpace``: continuous, or the exact zero-order-hold model at the run's sample
  time.
* :func:`closed_loop_statespace`: the delay-free sampled loop: the axis's ``u = -K (x - r)``
  with the reference (position, velocity) as inputs and (x1, x2, u) as outputs; an lti
  plant's ``u = -K x + (K Nx + Nu) r`` with ``r`` as input and (y, u) as outputs.

python-control is the ``[control]`` / ``[test]`` extra; a missing one is a one-line error.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from .config import Config, ConfigError

if TYPE_CHECKING:
    import pandas as pd

# a run is duck-typed (``.trace``: column -> array): npcs.result calls in here, not back
RunResult = Any

__all__ = ["to_pandas", "to_control", "plant_statespace", "closed_loop_statespace"]


def _control() -> Any:
    try:
        import control
    except ImportError:
        raise ConfigError(
            "python-control is needed: pip install 'npcs[test]' (or pip install control)"
        ) from None
    return control


def _trace(result: RunResult) -> dict[str, np.ndarray]:
    if not result.trace:
        raise ValueError("the run kept no trace (simulate it with trace=True)")
    return result.trace


def to_pandas(result: RunResult) -> pd.DataFrame:
    """The trace, one row per tick, indexed by ``t`` [s]."""
    import pandas as pd

    trace = _trace(result)
    frame = pd.DataFrame({k: np.asarray(v) for k, v in trace.items() if k != "t"})
    frame.index = pd.Index(np.asarray(trace["t"]), name="t")
    return frame


def to_control(result: RunResult) -> Any:
    """The run as ``control.TimeResponseData`` (one axis: states and outputs x1, x2; inputs
    u and r; an lti plant: states x, outputs y, inputs u and r)."""
    control = _control()
    trace = _trace(result)
    cfg = getattr(result, "config", None)
    if cfg is not None and cfg.plant.kind == "lti":
        return _lti_response(control, trace, cfg)
    if "x1" not in trace:
        raise ValueError(
            "to_control covers the one-axis plant and lti plants (this trace has per-axis columns)"
        )
    states = np.vstack([trace["x1"], trace["x2"]])
    inputs = np.vstack([trace["u"], trace["r"]])
    return control.TimeResponseData(
        np.asarray(trace["t"]),
        states.copy(),
        states,
        inputs,
        output_labels=["x1", "x2"],
        state_labels=["x1", "x2"],
        input_labels=["u", "r"],
        title="npcs run",
        sysname="npcs",
    )


def _lti_response(control: Any, trace: dict[str, np.ndarray], cfg: Config) -> Any:
    from .metrics import AXIS_NAMES

    lti = cfg.plant.lti
    n, m, p = lti.n_states, lti.n_inputs, lti.n_outputs
    rows = max(m, p)

    def col(q: str, i: int) -> np.ndarray:
        return np.asarray(trace[q if rows == 1 else f"{q}_{AXIS_NAMES[i]}"])

    states = np.vstack([col("x2", i) for i in range(n)])
    outputs = np.vstack([col("x1", i) for i in range(p)])
    inputs = np.vstack([*(col("u", i) for i in range(m)), col("r", 0)])
    return control.TimeResponseData(
        np.asarray(trace["t"]),
        outputs,
        states,
        inputs,
        output_labels=[f"y{i + 1}" for i in range(p)],
        state_labels=[f"x{i + 1}" for i in range(n)],
        input_labels=[*(f"u{i + 1}" for i in range(m)), "r"],
        title="npcs run",
        sysname="npcs",
    )


def _axis(cfg: Config) -> tuple[float, float]:
    if cfg.plant.kind != "axis":
        raise ConfigError(
            f"plant.kind = {cfg.plant.kind!r}: the state-space form covers the axis and lti plants"
        )
    from .model import theta_schedule

    theta = theta_schedule(cfg.plant.variation, np.zeros(1))[0]
    return float(theta[0]), float(theta[1])


def plant_statespace(cfg: Config, *, discrete: bool = True) -> Any:
    """``x1' = x2, x2' = theta1 u + theta2 x2`` (the bias left out) or an lti plant's
    ``(A, B, C)`` as ``control.StateSpace``, sampled exactly at ``sim.time_step_s`` unless
    ``discrete`` is false."""
    control = _control()
    if cfg.plant.kind == "lti":
        from .lti import LtiModel

        mdl = LtiModel.from_config(cfg.plant.lti, cfg.sim.time_step_s)
        d = np.zeros((mdl.p, mdl.m))
        if not discrete:
            return control.ss(mdl.a, mdl.b, mdl.c, d)
        return control.ss(mdl.phi, mdl.gamma, mdl.c, d, mdl.dt)
    t1, t2 = _axis(cfg)
    if not discrete:
        return control.ss([[0.0, 1.0], [0.0, t2]], [[0.0], [t1]], np.eye(2), np.zeros((2, 1)))
    from .model import linear_model

    phi, gamma = linear_model(np.array([t1, t2, 0.0]), cfg.sim.time_step_s)
    return control.ss(phi, gamma.reshape(2, 1), np.eye(2), np.zeros((2, 1)), cfg.sim.time_step_s)


def closed_loop_statespace(cfg: Config) -> Any:
    """The sampled loop without delay, ``x+ = (Phi - Gamma K) x + Gamma K r``: inputs the
    reference (position, velocity), outputs (x1, x2, u); an lti plant's
    ``x+ = (Phi - Gamma K) x + Gamma (K Nx + Nu) r``: input r, outputs (y, u)."""
    control = _control()
    if cfg.plant.kind == "lti":
        from .control.lti import LtiDesign

        des = LtiDesign.from_config(cfg)
        mdl, k = des.model, des.gain
        f = des.ref_gain[:, None]
        c = np.vstack([mdl.c, -k])
        d = np.vstack([np.zeros((mdl.p, 1)), f])
        return control.ss(mdl.phi - mdl.gamma @ k, mdl.gamma @ f, c, d, mdl.dt)
    from .control.lqr import axis_lqr_gain
    from .model import linear_model

    t1, t2 = _axis(cfg)
    phi, gamma = linear_model(np.array([t1, t2, 0.0]), cfg.sim.time_step_s)
    k = axis_lqr_gain(cfg.controller.axis_q, cfg.controller.axis_r).reshape(1, 2)
    g = gamma.reshape(2, 1)
    c = np.vstack([np.eye(2), -k])
    d = np.vstack([np.zeros((2, 2)), k])
    return control.ss(phi - g @ k, g @ k, c, d, cfg.sim.time_step_s)
