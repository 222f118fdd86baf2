"""The paper's offline experiments (DESIGN.md section 5) as a plan of runs.

Every experiment starts from the same base config (the paper's offline base scenario, or the
user's file) and varies one thing; every point runs on several seeds. A point that equals the
base scenario is the same run in every experiment that contains it and is computed once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import Config, load_config
from .store import RunSpec

__all__ = [
    "ARM",
    "BEYOND",
    "CONTROLLERS",
    "ESTIMATORS",
    "EXPERIMENTS",
    "FEATURES",
    "FULL",
    "QUICK",
    "Scale",
    "paper_plan",
]


@dataclass(frozen=True)
class Scale:
    seeds: int
    delays_s: tuple[float, ...]
    margins: tuple[int, ...]
    losses: tuple[float, ...]
    arm_seeds: int = 1
    lambdas: tuple[float, ...] = (0.9, 0.95, 0.98, 0.99, 0.995, 0.999)
    extra_delays_s: tuple[float, ...] = (0.0, 0.01, 0.025, 0.05, 0.1, 0.2)
    extra_jitters_s: tuple[float, ...] = (0.0, 0.01, 0.025, 0.05, 0.1)
    mpc: bool = True
    """The MPC in the controllers experiment (a run costs about 10 s of OSQP solves: the quick
    plan leaves it to the full one)."""


QUICK = Scale(
    seeds=3,
    delays_s=(0.05, 0.1, 0.125, 0.15, 0.2),
    margins=(1, 2, 4, 8, 16, 32),
    losses=(0.0, 0.1, 0.25, 0.4),
    mpc=False,
)
FULL = Scale(
    seeds=20,
    delays_s=(0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2),
    margins=(1, 2, 3, 4, 6, 8, 12, 16, 24, 32),
    losses=(0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.35, 0.5),
    arm_seeds=3,
)

EXPERIMENTS = (
    "estimator",
    "predictor",
    "no-predictor",
    "no-predictor-delayed",
    "delay",
    "margin",
    "margin-every",
    "margin-bursty",
    "loss",
    "features",
)
# beyond the paper: the forgetting factor, the long-baseline estimator, where the loop without
# predictor fails (both readings), and what extra delay or jitter doubles the RSS
BEYOND = (
    "lambda",
    "lambda-long",
    "estimators",
    "delay-long",
    "delay-no-predictor",
    "delay-delayed-lqr",
    "gap-delay",
    "gap-jitter",
    "controllers",
    "controllers-arm",
)
ARM = "arm"  # the UR5 in MuJoCo, a 0.1 m circle in 3-D (needs the [robot] extra)
CONTROLLERS: dict[str, tuple[str, ...]] = {
    "lqr (paper)": (),
    "lqr servo": ("controller.tracking=servo",),
    "servo + kalman": ("controller.tracking=servo", "controller.state_filter=kalman"),
    "mpc": ("controller.kind=mpc",),
}
"""Beyond the paper: controllers that follow the path (experiments 'controllers' on the axis and
'controllers-arm' on the UR5; docs/controllers.md)."""
LONG_DELAYS_S = (0.25, 0.3)  # past the paper's range: RTTs of 0.5 and 0.6 s

DELAYED_LQR: tuple[str, ...] = ("controller.use_predictor=false", "controller.without_predictor=delayed_lqr")
ANSWER_EVERY = 8
"""The margin scenario of a controller that answers every 8th state packet (one per 64 ms)."""
BURSTY: tuple[str, ...] = (
    "network.forward.loss.kind=gilbert",
    "network.forward.loss.rate=0.2",
    "network.forward.loss.mean_burst=10",
    "network.feedback.loss.kind=gilbert",
    "network.feedback.loss.rate=0.2",
    "network.feedback.loss.mean_burst=10",
)
"""The margin scenario of bursty loss: Gilbert-Elliott, 20 % each way in bursts of 10 packets."""
VELOCITY_NOISE = "plant.noise_std=[0.001, 0.01]"
"""Tenfold velocity noise (1 cm/s), where the one-tick regression's errors-in-variables bias shows."""
ESTIMATORS: dict[str, tuple[str, ...]] = {
    "1 tick (paper)": (),
    "25 ticks": ("controller.estimator_baseline_ticks=25",),
    "1 tick, 1 cm/s velocity noise": (VELOCITY_NOISE,),
    "25 ticks, 1 cm/s velocity noise": (VELOCITY_NOISE, "controller.estimator_baseline_ticks=25"),
}
LONG_BASELINE: tuple[str, ...] = ("controller.estimator_baseline_ticks=25",)
GAP_BASE: tuple[str, ...] = (
    "network.forward.delay.kind=constant",
    "network.feedback.delay.kind=constant",
)
"""The paper's real-time runs: a constant 125 ms each way; the gap experiments add to it."""

# ablations: label -> overrides (every feature on is the paper's configuration)
FEATURES: dict[str, tuple[str, ...]] = {
    "all on": (),
    "no integrator": ("controller.use_integrator=false",),
    "no old control": ("controller.use_old_control=false",),
    "no estimator": ("controller.use_estimator=false",),
    "all off": (
        "controller.use_integrator=false",
        "controller.use_old_control=false",
        "controller.use_estimator=false",
    ),
}


def _both(key: str, value: Any) -> list[str]:
    return [f"network.forward.{key}={value}", f"network.feedback.{key}={value}"]


def _delay(d: float, ratio: float = 0.8) -> list[str]:
    """Base delay ``d`` each way with a variation proportional to it (100 ms at 125 ms)."""
    return _both("delay.base_s", d) + _both("delay.variation_s", round(ratio * d, 6))


def paper_plan(
    scale: Scale,
    *,
    config_path: str | Path | None = None,
    overrides: list[str] | None = None,
    first_seed: int = 0,
    arm: bool = True,
) -> list[RunSpec]:
    """All runs of the offline experiments, in report order (``arm``: include the UR5 runs)."""
    base = list(overrides or [])
    specs: list[RunSpec] = []

    def add(
        experiment: str, param: str, value: Any, extra: list[str], seed: int, trace: bool = False
    ) -> None:
        cfg: Config = load_config(config_path, [*base, *extra, f"sim.seed={seed}"])
        specs.append(RunSpec(experiment, param, value, seed, cfg, keep_trace=trace))

    seeds = range(first_seed, first_seed + scale.seeds)
    for seed in seeds:
        first = seed == first_seed
        add("estimator", "time", "base", [], seed, trace=first)
        add("predictor", "time", "base", [], seed, trace=first)
        add("no-predictor", "time", "paper's reading", ["controller.use_predictor=false"], seed, trace=first)
        add("no-predictor-delayed", "time", "delayed LQR", list(DELAYED_LQR), seed, trace=first)
        for d in scale.delays_s:
            add("delay", "base_delay_s", d, _delay(d), seed)
        for m in scale.margins:
            add("margin", "delay_margin", m, [f"controller.delay_margin={m}"], seed)
            every = [f"controller.answer_every={ANSWER_EVERY}", f"controller.delay_margin={m}"]
            add("margin-every", "delay_margin", m, every, seed)
            add("margin-bursty", "delay_margin", m, [*BURSTY, f"controller.delay_margin={m}"], seed)
        for p in scale.losses:
            extra = _both("loss.kind", "bernoulli") + _both("loss.rate", p) if p > 0 else []
            add("loss", "loss_rate", p, extra, seed)
        for label, extra_f in FEATURES.items():
            add("features", "features", label, list(extra_f), seed)
        # beyond the paper
        for lam in scale.lambdas:
            add("lambda", "forgetting_factor", lam, [f"controller.forgetting_factor={lam}"], seed)
            add(
                "lambda-long",
                "forgetting_factor",
                lam,
                [*LONG_BASELINE, f"controller.forgetting_factor={lam}"],
                seed,
            )
        for label, extra_e in ESTIMATORS.items():
            add("estimators", "estimator", label, list(extra_e), seed)
        for d in LONG_DELAYS_S:
            add("delay-long", "base_delay_s", d, _delay(d), seed)
        for d in (*scale.delays_s, *LONG_DELAYS_S):
            add("delay-no-predictor", "base_delay_s", d, [*_delay(d), "controller.use_predictor=false"], seed)
            add("delay-delayed-lqr", "base_delay_s", d, [*_delay(d), *DELAYED_LQR], seed)
        for e in scale.extra_delays_s:
            add(
                "gap-delay",
                "extra_delay_s",
                e,
                [*GAP_BASE, *_both("delay.base_s", round(0.125 + e, 6))],
                seed,
            )
        for j in scale.extra_jitters_s:
            jitter = (
                ["network.forward.delay.kind=sines", "network.feedback.delay.kind=sines"] if j > 0 else []
            )
            add("gap-jitter", "extra_jitter_s", j, [*GAP_BASE, *jitter, *_both("delay.variation_s", j)], seed)
        for label, extra_c in CONTROLLERS.items():
            if scale.mpc or "controller.kind=mpc" not in extra_c:
                add("controllers", "controller", label, list(extra_c), seed, trace=first)
    if arm:
        for seed in range(first_seed, first_seed + scale.arm_seeds):
            first = seed == first_seed
            add(ARM, "estimator", "1 tick (paper)", ["plant.kind=ur5"], seed, trace=first)
            add(ARM, "estimator", "25 ticks", ["plant.kind=ur5", *LONG_BASELINE], seed, trace=first)
            for label, extra_c in CONTROLLERS.items():
                if label == "servo + kalman" or label.startswith("lqr (") or scale.mpc:
                    add(
                        "controllers-arm",
                        "controller",
                        label,
                        ["plant.kind=ur5", *extra_c],
                        seed,
                        trace=first,
                    )
    return specs


@dataclass(frozen=True)
class RealtimeScale:
    duration_s: float
    delays_s: tuple[float, ...]
    margins: tuple[int, ...]
    losses: tuple[float, ...]
    seeds: int = 1


RT_QUICK = RealtimeScale(20.0, (0.05, 0.125, 0.2), (1, 4, 16), (0.0, 0.1, 0.25))
RT_FULL = RealtimeScale(
    60.0,
    (0.05, 0.075, 0.1, 0.125, 0.15, 0.175, 0.2),
    (1, 2, 4, 8, 16, 32),
    (0.0, 0.05, 0.1, 0.15, 0.2, 0.25),
)
REALTIME = ("rt-delay", "rt-margin", "rt-loss")


def _tb_both(key: str, value: Any) -> list[str]:
    return [f"testbed.forward.{key}={value}", f"testbed.feedback.{key}={value}"]


def realtime_plan(
    scale: RealtimeScale,
    *,
    config_path: str | Path | None = None,
    overrides: list[str] | None = None,
    first_seed: int = 0,
) -> list[RunSpec]:
    """The paper's real-time experiments over the testbed: the bottleneck's base delay
    (constant, 50-200 ms each way), the delay margin (with the measured outgoing bandwidth),
    and loss at the bottleneck (0-25 % each way); 25 Mbit/s and the default cross traffic."""
    base = [*(overrides or []), f"sim.duration_s={scale.duration_s}", "sim.eval_start_s=5"]
    specs: list[RunSpec] = []

    def add(experiment: str, param: str, value: Any, extra: list[str], seed: int) -> None:
        cfg = load_config(config_path, [*base, *extra, f"sim.seed={seed}"])
        specs.append(RunSpec(experiment, param, value, seed, cfg, runner="testbed"))

    for seed in range(first_seed, first_seed + scale.seeds):
        for d in scale.delays_s:
            add("rt-delay", "base_delay_s", d, _tb_both("delay.base_s", d), seed)
        for m in scale.margins:
            add("rt-margin", "delay_margin", m, [f"controller.delay_margin={m}"], seed)
        for p in scale.losses:
            extra = _tb_both("loss.kind", "bernoulli") + _tb_both("loss.rate", p) if p > 0 else []
            add("rt-loss", "loss_rate", p, extra, seed)
    return specs
