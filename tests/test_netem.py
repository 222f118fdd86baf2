"""netem's delay distributions, correlation and gemodel loss: parsing, sampling, channels, config."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from npcs.config import ConfigError, config_to_toml, load_config
from npcs.network.channel import make_channel
from npcs.network.netem import (
    GEModel,
    NetemDelaySpec,
    NetemError,
    correlated_uniforms,
    load_table,
    parse_netem_delay,
    quantile,
    sample_delays,
    sample_gemodel,
)
from npcs.sim.offline import simulate

TC_TABLES = Path("/usr/lib/x86_64-linux-gnu/tc")
N = 200_000


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("text", "spec"),
    [
        ("100ms", NetemDelaySpec(0.1)),
        ("delay 100ms 20ms", NetemDelaySpec(0.1, 0.02)),
        ("100ms 20ms 25%", NetemDelaySpec(0.1, 0.02, 0.25)),
        ("100ms 20ms 25% distribution pareto", NetemDelaySpec(0.1, 0.02, 0.25, "pareto")),
        ("1.5s 800us distribution normal", NetemDelaySpec(1.5, 0.0008, 0.0, "normal")),
        ("50ms 10ms 0 distribution my.dist", NetemDelaySpec(0.05, 0.01, 0.0, "table", "my.dist")),
    ],
)
def test_netem_delay_syntax(text: str, spec: NetemDelaySpec) -> None:
    got = parse_netem_delay(text)
    assert got.distribution == spec.distribution and got.table_path == spec.table_path
    assert (got.mean_s, got.jitter_s, got.correlation) == pytest.approx(
        (spec.mean_s, spec.jitter_s, spec.correlation)
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("100", "with a unit"),
        ("100ms 20ms 125%", "within 0 .. 100%"),
        ("100ms 20ms distribution", "distribution takes one name"),
        ("100ms distribution normal", "needs a jitter"),
        ("100ms 1ms 2% 3% 4%", "expected TIME"),
    ],
)
def test_bad_netem_delays(text: str, message: str) -> None:
    with pytest.raises(NetemError, match=message):
        parse_netem_delay(text)


def test_config_netem_string_is_the_same_as_the_keys(tmp_path: Path) -> None:
    a = load_config(
        None, ["network.forward.delay.netem=100ms 20ms 25% distribution pareto"]
    ).network.forward.delay
    b = load_config(
        None,
        ["network.forward.delay.kind=pareto", "network.forward.delay.base_s=0.1", "network.forward.delay.jitter_s=0.02",
         "network.forward.delay.correlation=0.25"],
    ).network.forward.delay  # fmt: skip
    assert (a.kind, a.base_s, a.jitter_s, a.correlation) == (b.kind, b.base_s, b.jitter_s, b.correlation)
    # the resolved config (string and keys) loads back
    cfg = load_config(None, ["network.forward.delay.netem=100ms 20ms 25% distribution pareto"])
    f = tmp_path / "resolved.toml"
    f.write_text(config_to_toml(cfg))
    assert load_config(f) == cfg
    with pytest.raises(
        ConfigError,
        match=r"^network\.forward\.delay: netem '100ms 20ms' sets base_s = 0\.1, but base_s = 0\.2",
    ):
        load_config(None, ["network.forward.delay.netem=100ms 20ms", "network.forward.delay.base_s=0.2"])
    with pytest.raises(ConfigError, match=r"network\.forward\.delay\.jitter_s: kind 'normal' draws"):
        load_config(None, ["network.forward.delay.kind=normal"])
    with pytest.raises(
        ConfigError, match=r"network\.feedback\.delay\.jitter_s: set to 0\.01, but delay kind 'sines'"
    ):
        load_config(None, ["network.feedback.delay.jitter_s=0.01"])


# ---------------------------------------------------------------------- the distributions


def test_uniform_is_netems_draw_without_a_table() -> None:
    d, _ = sample_delays(NetemDelaySpec(0.1, 0.02), rng(1), N)
    assert d.min() >= 0.08 and d.max() < 0.12
    assert d.mean() == pytest.approx(0.1, abs=4 * 0.02 / math.sqrt(3 * N))
    assert d.std() == pytest.approx(0.02 / math.sqrt(3), rel=0.01)


@pytest.mark.parametrize("name", ["normal", "pareto", "paretonormal"])
def test_quantiles_are_netems_own_tables(name: str) -> None:
    f = TC_TABLES / f"{name}.dist"
    if not f.is_file():
        pytest.skip(f"iproute2's {f} is not here (Debian iproute2 ships it)")
    table = load_table(f)
    u = (np.arange(table.size) + 0.5) / table.size
    diff = np.abs(quantile(name, u) - table)
    # the same curve to the table's resolution; only the table's outermost entries differ
    assert np.median(diff) < 1e-3 and np.percentile(diff, 99) < 0.01
    assert quantile(name, u).mean() == pytest.approx(table.mean(), abs=2e-3)


def test_normal_and_pareto_moments() -> None:
    d, _ = sample_delays(NetemDelaySpec(0.1, 0.02, 0.0, "normal"), rng(2), N)
    assert d.mean() == pytest.approx(0.1, abs=4 * 0.02 / math.sqrt(N))
    assert d.std() == pytest.approx(0.02, rel=0.01)
    # netem's pareto: shape 3, mean 0, scale 4/3 (std 2/sqrt(3) uncapped), capped at 4
    from scipy.integrate import quad

    capped = lambda u: min((4 / 3) * ((1 - u) ** (-1 / 3) - 1.5), 32767 / 8192)  # noqa: E731
    mean_t = quad(capped, 0, 1, limit=200)[0]
    d, _ = sample_delays(NetemDelaySpec(0.1, 0.02, 0.0, "pareto"), rng(3), N)
    assert d.mean() == pytest.approx(0.1 + 0.02 * mean_t, abs=4 * 0.03 / math.sqrt(N))
    assert d.min() == pytest.approx(0.1 - 0.02 * 2 / 3, abs=1e-4)  # the Pareto's lower end
    assert d.max() <= 0.1 + 0.02 * 4


def test_a_table_file_of_netems_normal_is_the_normal(tmp_path: Path) -> None:
    f = TC_TABLES / "normal.dist"
    if not f.is_file():
        pytest.skip("iproute2's normal.dist is not here")
    a, _ = sample_delays(NetemDelaySpec(0.1, 0.02, 0.0, "table", str(f)), rng(4), N, table=load_table(f))
    assert a.mean() == pytest.approx(0.1, abs=4 * 0.02 / math.sqrt(N)) and a.std() == pytest.approx(
        0.02, rel=0.01
    )
    # samples (a trace's delays) become a standardised empirical distribution
    samples = tmp_path / "samples.txt"
    samples.write_text("\n".join(str(x) for x in rng(5).exponential(0.01, 5000)) + "\n")
    t = load_table(samples)
    assert t.mean() == pytest.approx(0.0, abs=1e-12) and t.std() == pytest.approx(1.0)


def test_correlation_is_netems_blend() -> None:
    for c in (0.25, 0.75):
        u = correlated_uniforms(rng(6), N, c)
        lag1 = np.corrcoef(u[:-1], u[1:])[0, 1]
        assert lag1 == pytest.approx(c, abs=0.01)
        # netem's blend narrows the spread: var = (1 - c) / (1 + c) / 12
        assert u.var() == pytest.approx((1 - c) / (1 + c) / 12, rel=0.02)
    # blocks continue one sequence: two blocks are the whole, draw for draw
    spec = NetemDelaySpec(0.1, 0.02, 0.5)
    whole, _ = sample_delays(spec, rng(7), 2000)
    g = rng(7)
    first, last = sample_delays(spec, g, 1000)
    second, _ = sample_delays(spec, g, 1000, last_u=last)
    np.testing.assert_allclose(np.concatenate([first, second]), whole, rtol=0, atol=1e-15)


# ---------------------------------------------------------------------- gemodel


@pytest.mark.parametrize(
    "model",
    [GEModel(0.05, 0.3), GEModel(0.01, 0.5, 0.7, 0.002), GEModel(0.2, 0.8)],
)
def test_gemodel_loss_rate_and_bursts(model: GEModel) -> None:
    lost, _ = sample_gemodel(model, rng(8), N)
    rate = lost.mean()
    assert rate == pytest.approx(model.loss_rate, abs=5 * math.sqrt(model.loss_rate / N * 10))
    if model.one_minus_h == 1.0 and model.one_minus_k == 0.0:
        runs = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
        bursts = (runs == 1).sum()
        assert lost.sum() / bursts == pytest.approx(1 / model.r, rel=0.05)  # the bad state's stay


def test_gemodel_defaults_are_netems() -> None:
    loss = load_config(
        None, ["network.forward.loss.kind=gemodel", "network.forward.loss.p=0.1"]
    ).network.forward.loss
    assert (loss.r, loss.one_minus_h, loss.one_minus_k) == (None, 1.0, 0.0)
    ch = make_channel(load_config(None, ["network.forward.loss.kind=gemodel", "network.forward.loss.p=0.1",
                                         "network.forward.delay.kind=constant"]).network.forward, rng(0), rng(9))  # fmt: skip
    # r = 1 - p: the Bernoulli special case, independent losses at rate p
    arrivals = [ch.transmit(k * 0.008, 60) for k in range(50_000)]
    lost = np.array([a is None for a in arrivals])
    assert lost.mean() == pytest.approx(0.1, abs=4 * math.sqrt(0.09 / 50_000))
    assert np.corrcoef(lost[:-1], lost[1:])[0, 1] == pytest.approx(0.0, abs=0.02)
    with pytest.raises(
        ConfigError, match=r"network\.forward\.loss\.p: set to 0\.1, but loss kind 'bernoulli'"
    ):
        load_config(None, ["network.forward.loss.kind=bernoulli", "network.forward.loss.p=0.1"])


# ---------------------------------------------------------------------- in a run


def test_netem_channels_run_deterministically_and_alike_on_both_engines() -> None:
    sets = [
        "sim.duration_s=8", "network.forward.delay.netem=60ms 20ms 25% distribution paretonormal",
        "network.feedback.delay.netem=40ms 10ms", "network.feedback.loss.kind=gemodel",
        "network.feedback.loss.p=0.02", "network.feedback.loss.r=0.25",
    ]  # fmt: skip
    cfg = load_config(None, sets)
    a, b = simulate(cfg), simulate(cfg)
    o = simulate(load_config(None, [*sets, "sim.engine=objects"]))
    for name in a.trace:
        assert np.array_equal(a.trace[name], b.trace[name], equal_nan=True), name
        assert np.array_equal(a.trace[name], o.trace[name], equal_nan=True), name
    m = a.metrics
    assert not m["diverged"]
    lost = 1 - m["state_packets_delivered"] / m["state_packets_sent"]
    assert lost == pytest.approx(GEModel(0.02, 0.25).loss_rate, abs=0.04)
    assert m["mean_feedback_delay_s"] == pytest.approx(0.04, abs=0.003)  # uniform +-10 ms around 40 ms
    c = simulate(load_config(None, [*sets, "sim.seed=1"]))
    assert not np.array_equal(a.trace["feedback_delay"], c.trace["feedback_delay"], equal_nan=True)


def test_a_netem_channel_is_ready_before_its_first_packet() -> None:
    # the relay's real-time loop must not import scipy at its first datagram (it held the
    # first packets of a run for 0.8 s): the channel draws its first block when built
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from npcs.config import load_config\n"
        "from npcs.network.channel import make_channels\n"
        "cfg = load_config(None, ['network.feedback.delay.netem=30ms 5ms 25% distribution normal'])\n"
        "fw, fb = make_channels(cfg)\n"
        "print('scipy.signal' in sys.modules, 'scipy.special' in sys.modules)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["True", "True"]
