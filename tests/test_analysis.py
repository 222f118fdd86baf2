"""npcs.analysis against independent oracles: the compact delayed loop's eigenvalues,
python-control's margins, a Monte Carlo run of the jump linear system, the simulator, and the
command line's keys and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from npcs import load_config
from npcs.analysis import analyze, boundary_rtt_ticks, constant_rtt_radius, mjls, simulate_check
from npcs.analysis.core import _Point, _point, network_modes
from npcs.analysis.lifted import Branch, LiftedLoop, LoopSpec
from npcs.analysis.mjls import NetworkModes, ms_spectral_radius, stationary_moments
from npcs.cli import main
from npcs.config import Config
from npcs.control.lqr import axis_delay_margin, axis_lqr_gain
from oracles import delayed_loop_radius

T = 0.008
GAIN = axis_lqr_gain((1.0, 0.5), 0.1)
EXACT = ["plant.variation=none", "controller.use_estimator=false"]


def constant_rtt(d: int) -> list[str]:
    half = 0.5 * d * T - 1e-7
    return [
        f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", f"base_s={half}")
    ]


def _lifted(cfg: Config) -> tuple[_Point, LiftedLoop, NetworkModes]:
    """The point, its lifted loop (long enough for every RTT and estimate) and network modes."""
    pt = _point(cfg)
    est_max = max(e for e, _ in pt.rtt.estimates(8))
    loop = LiftedLoop(pt.spec, LiftedLoop.needed_length(pt.spec, pt.rtt.max_rtt, est_max))
    return pt, loop, network_modes(loop, pt.rtt, pt.feedback, pt.forward)


def loss(kind: str, rate: float, *extra: str) -> list[str]:
    return [
        f"network.{c}.loss.{k}"
        for c in ("forward", "feedback")
        for k in (f"kind={kind}", f"rate={rate}", *extra)
    ]


@pytest.mark.parametrize("mode", ["paper", "delayed_lqr"])
def test_boundary_without_predictor_is_46_stable_47_unstable(mode: str) -> None:
    spec = LoopSpec(T, (float(GAIN[0]), float(GAIN[1])), mode=mode)  # type: ignore[arg-type]
    radii = {d: constant_rtt_radius(spec, d) for d in (0, 10, 45, 46, 47, 48)}
    for d, r in radii.items():
        assert r == pytest.approx(delayed_loop_radius(d), abs=1e-9)
    assert radii[46] < 1.0 < radii[47]
    assert boundary_rtt_ticks(spec) == 47


def test_predictor_with_exact_model_keeps_the_delay_free_poles() -> None:
    # every prediction is exact: the lifted loop's radius is that of Phi - Gamma K at any RTT
    # the window covers
    spec = LoopSpec(T, (float(GAIN[0]), float(GAIN[1])), mode="predictor")
    phi = np.array([[1.0, T], [0.0, 1.0]])
    gamma = np.array([0.5 * T * T, T])
    free = float(np.max(np.abs(np.linalg.eigvals(phi - np.outer(gamma, GAIN)))))
    for d in (0, 31, 60, 92):
        assert constant_rtt_radius(spec, d) == pytest.approx(free, abs=1e-9)


def test_past_the_horizons_reach_the_boundary_is_the_simulators() -> None:
    """Past the horizon's reach (a predicted arrival capped at 92 ticks) the controller's
    timeline and the plant's register part, and the prediction's error feeds back: the whole
    networked loop's radius decides, not that of the loop on V = R (which stays below 1 to
    144 ticks). Within the reach the two are equal. The simulator agrees with the boundary:
    200 s at one tick below it stay stable, at three ticks above it they are flagged."""
    from npcs import simulate
    from npcs.analysis.core import loop_spec

    cfg = load_config(None, [*EXACT, *constant_rtt(31)])
    spec = loop_spec(cfg)
    for d in (31, 92, 110):
        loop = LiftedLoop(spec, LiftedLoop.needed_length(spec, d, d))
        a = loop.constant_rtt_matrix(d)[:, : loop.n]
        keep = loop.networked_index
        whole = float(np.max(np.abs(np.linalg.eigvals(a[np.ix_(keep, keep)]))))
        on_v_eq_r = float(np.max(np.abs(np.linalg.eigvals(loop.networked_reduced(a)))))
        assert constant_rtt_radius(spec, d) == pytest.approx(whole, abs=1e-12)
        if spec.arrival_offset(d) == d:
            assert on_v_eq_r == pytest.approx(whole, abs=1e-9)
        else:
            assert on_v_eq_r < whole - 1e-3
    bound = boundary_rtt_ticks(spec)
    assert bound == 120 and spec.arrival_offset(bound) < bound
    for d, unstable in ((bound - 1, False), (bound + 3, True)):
        point = load_config(None, [*EXACT, *constant_rtt(d), "sim.duration_s=200"])
        run = simulate(point)
        assert run.metrics.unstable is unstable, (d, run.metrics.unstable_reason)
        # the mean-square analysis (one branch: every packet on time) says the same, and
        # where stable its RSS is the simulated one (the prediction's error dominates it)
        got = analyze(point, boundary=False)
        assert got["ms_stable"] is not unstable
        if not unstable:
            assert 0.9 < run.metrics.rss / got["expected_rss"] < 1.1


@pytest.mark.parametrize(
    "q,r,damping", [((1.0, 0.5), 0.1, 0.0), ((4.0, 0.1), 0.5, 0.0), ((1.0, 0.5), 0.1, -0.5)]
)
def test_delay_margin_equals_python_control(q: tuple[float, float], r: float, damping: float) -> None:
    control = pytest.importorskip("control")
    k = axis_lqr_gain(q, r)
    a = np.array([[0.0, 1.0], [0.0, damping]])
    b = np.array([[0.0], [1.0]])
    _, pm, _, wcp = control.margin(control.ss(a, b, k.reshape(1, 2), 0.0))
    got = axis_delay_margin(k, (1.0, damping, 0.0))
    assert got.delay_s == pytest.approx(np.deg2rad(pm) / wcp, abs=1e-6)
    assert got.crossover_rad_s == pytest.approx(wcp, rel=1e-9)


def _monte_carlo(loop: LiftedLoop, modes, rtt_pmf: np.ndarray, chains: int, steps: int, seed: int) -> float:
    """E[e1^2] of the jump linear system by simulation, chains in parallel: each step draws a
    branch of the chain's mode, and for an arriving answer its round trip."""
    rng = np.random.default_rng(seed)
    spec = loop.spec
    cache: dict[tuple[int | None, int | None], np.ndarray] = {}

    def matrix(est: int | None, d: int | None) -> np.ndarray:
        if (est, d) not in cache:
            keep = np.ones(loop.L)
            if est is not None and d is not None:
                pmf = np.zeros(d + 1)
                pmf[d] = 1.0
                keep = loop.keep_for(est, pmf)
            cache[(est, d)] = loop.step_matrix(Branch(1.0, est, keep))
        return cache[(est, d)]

    z = np.zeros((chains, loop.n))
    phase = rng.uniform(0.0, 2.0 * np.pi, chains)
    w = spec.amplitude * np.stack([np.sin(phase), np.cos(phase)], axis=1)
    rot = spec.rotation()
    mode = rng.choice(modes.n_modes, size=chains, p=modes.stationary)
    cum = np.cumsum(modes.transition, axis=1)
    acc, count = 0.0, 0
    for step in range(steps):
        xi = np.concatenate([z, spec.noise_std * rng.standard_normal((chains, 2)), w], axis=1)
        new = np.empty_like(z)
        for m in range(modes.n_modes):
            rows = np.nonzero(mode == m)[0]
            branches = modes.branches[m]
            probs = np.array([b.probability for b in branches])
            pick = rng.choice(len(branches), size=rows.size, p=probs / probs.sum())
            for bi, b in enumerate(branches):
                sel = rows[pick == bi]
                if sel.size == 0:
                    continue
                if b.rtt_estimate is None or b.keep.min() == 1.0:
                    new[sel] = xi[sel] @ matrix(b.rtt_estimate, None).T
                    continue
                ds = rng.choice(rtt_pmf.size, size=sel.size, p=rtt_pmf)
                for d in np.unique(ds):
                    s2 = sel[ds == d]
                    new[s2] = xi[s2] @ matrix(b.rtt_estimate, int(d)).T
        z = new
        w = w @ rot.T
        u = rng.random(chains)
        mode = np.array([int(np.searchsorted(cum[m], x)) for m, x in zip(mode, u, strict=True)])
        if step >= steps // 3:
            acc += float(np.mean(z[:, 2] ** 2))
            count += 1
    return acc / count


@pytest.mark.parametrize(
    "network",
    [
        loss("bernoulli", 0.2),
        loss("gilbert", 0.2, "mean_burst=2"),
        [
            *loss("bernoulli", 0.1),
            "network.forward.delay.kind=uniform",
            "network.forward.delay.jitter_s=0.012",
        ],
    ],
    ids=["bernoulli", "gilbert-elliott", "iid-delay"],
)
def test_moments_match_a_monte_carlo_run_of_the_jump_system(network: list[str]) -> None:
    # a small loop (3-tick RTT, 4-value window) so that the Monte Carlo run is long enough
    sets = [
        *EXACT,
        "controller.delay_margin=4",
        "controller.horizon=12",
        "network.forward.delay.base_s=0.0119999",
        "network.feedback.delay.kind=constant",
        "network.feedback.delay.base_s=0.0119999",
        *([] if "network.forward.delay.kind=uniform" in network else ["network.forward.delay.kind=constant"]),
        *network,
    ]
    pt, loop, modes = _lifted(load_config(None, sets))
    predicted = stationary_moments(loop, modes).s[2, 2]
    simulated = _monte_carlo(loop, modes, pt.rtt.rtt_pmf, chains=400, steps=1500, seed=3)
    assert simulated == pytest.approx(predicted, rel=0.06)


def test_mean_square_instability_beyond_the_boundary() -> None:
    cfg = load_config(None, [*EXACT, "controller.use_predictor=false", *constant_rtt(47)])
    out = analyze(cfg, boundary=False)
    assert out["spectral_radius"] > 1.0 and out["ms_stable"] is False
    assert out["expected_rss"] == float("inf")
    stable = analyze(load_config(None, [*EXACT, "controller.use_predictor=false", *constant_rtt(46)]))
    assert stable["ms_stable"] is True and np.isfinite(stable["expected_rss"])


@pytest.mark.parametrize(
    "network,ticks",
    [(loss("bernoulli", 0.1), (20, 47)), (loss("gilbert", 0.5, "mean_burst=8"), (8, 38))],
    ids=["bernoulli", "gilbert-elliott"],
)
def test_the_stability_certificate_never_claims_an_unstable_loop(
    network: list[str], ticks: tuple[int, ...]
) -> None:
    """The rough solve's Lyapunov certificate, which spares the tight probe, held against the
    spectral radius of T (ARPACK) on both sides of the boundary without predictor: it never
    proves an unstable loop, it does prove the stable one well inside, and the verdict of the
    moments is the spectral radius's either way."""
    proved = {}
    for d in ticks:
        _, loop, modes = _lifted(
            load_config(None, [*EXACT, "controller.use_predictor=false", *constant_rtt(d), *network])
        )
        radius = ms_spectral_radius(loop, modes)
        solver = mjls._Solver(loop, [mjls._Groups(loop, b) for b in modes.branches], modes, 1e-9, 10)
        proved[d] = mjls._certified_stable(solver, loop.networked_index)
        if radius >= 1.0:
            assert not proved[d], (d, radius)
        assert stationary_moments(loop, modes).ms_stable == (radius < 1.0), (d, radius)
    assert proved[ticks[0]] and not proved[ticks[1]]


@pytest.mark.parametrize(
    "sets,rel",
    [
        # without predictor the reference's lag dominates: nearly deterministic
        (["controller.use_predictor=false", *constant_rtt(20), *loss("bernoulli", 0.1)], 0.05),
        # with the predictor only the noise's paths differ: the median of 20 runs within 10 %
        ([*constant_rtt(31), *loss("bernoulli", 0.1)], 0.10),
        # netem's uniform jitter on the forward channel: independent round trips
        (
            [
                *constant_rtt(31),
                "network.forward.delay.kind=uniform",
                "network.forward.delay.base_s=0.125",
                "network.forward.delay.jitter_s=0.02",
            ],
            0.10,
        ),
    ],
    ids=["no-predictor", "predictor", "iid-delay"],
)
def test_expected_rss_matches_the_simulated_median(sets: list[str], rel: float) -> None:
    cfg = load_config(None, [*EXACT, *sets])
    predicted = analyze(cfg, boundary=False)["expected_rss"]
    simulated = simulate_check(cfg, seeds=20)
    assert simulated["simulated_unstable"] == 0 and simulated["simulated_clamped_runs"] == 0
    assert predicted == pytest.approx(simulated["simulated_rss_median"], rel=rel)


REQUIRED = {
    "delay_margin_s",
    "boundary_rtt_ticks",
    "spectral_radius",
    "ms_stable",
    "expected_cost",
    "expected_rss",
    "method",
}


def test_cli_json_has_the_keys_and_check_adds_the_ratio(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["analyze", *(f"--set={s}" for s in [*EXACT, *constant_rtt(31), *loss("bernoulli", 0.1)])]
    assert main([*args, "--json", "--check", "--seeds", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert REQUIRED | {"simulated_rss_median", "ratio"} <= set(out)
    assert out["boundary_rtt_ticks"] is None or out["boundary_rtt_ticks"] > 92
    assert out["ratio"] == pytest.approx(out["expected_rss"] / out["simulated_rss_median"])
    assert 0.5 < out["ratio"] < 2.0


def test_cli_grid_writes_table_and_maps(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    import pandas as pd

    args = ["analyze", *(f"--set={s}" for s in [*EXACT, *constant_rtt(31)])]
    code = main([*args, "--grid", "rtt_s=0.1,0.3", "--grid", "loss=0,0.2", "--out", str(tmp_path), "--json"])
    assert code == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 4 and all(set(r) >= REQUIRED for r in rows)
    table = pd.read_parquet(tmp_path / "analysis.parquet")
    assert list(table["rtt_s"]) == [0.1, 0.1, 0.3, 0.3] and list(table["loss"]) == [0.0, 0.2, 0.0, 0.2]
    # more delay or more loss: more error to the ideal
    rss = dict(zip(zip(table["rtt_s"], table["loss"], strict=True), table["expected_rss"], strict=True))
    assert rss[(0.1, 0.0)] < rss[(0.3, 0.0)] < rss[(0.3, 0.2)] and rss[(0.1, 0.0)] < rss[(0.1, 0.2)]
    for name in ("stability_map.png", "cost_map.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_grid_scans_each_controllers_boundary_once_and_jobs_agree(capsys: pytest.CaptureFixture[str]) -> None:
    """A grid over the controller has a boundary per controller (scanned once for each, beside
    the points, and filled into their rows: 120 ticks with the predictor, 47 without), and
    two jobs give the rows one job gives."""
    args = ["analyze", *(f"--set={s}" for s in [*EXACT, *constant_rtt(31)]), "--json"]
    grid = ["--grid", "controller.use_predictor=true,false", "--grid", "loss=0,0.1"]
    outs = []
    for jobs in ("1", "2"):
        assert main([*args, *grid, "--jobs", jobs]) == 0
        outs.append(json.loads(capsys.readouterr().out))
    found = {}
    for r in outs[0]:
        cfg = load_config(None, [*EXACT, f"controller.use_predictor={r['controller.use_predictor']}"])
        found[r["controller.use_predictor"]] = r["boundary_rtt_ticks"]
        assert r["boundary_rtt_ticks"] == boundary_rtt_ticks(_point(cfg).spec)
    assert len(set(found.values())) == 2, found
    slow = {"analysis_cpu_s"}
    assert [{k: v for k, v in r.items() if k not in slow} for r in outs[0]] == [
        {k: v for k, v in r.items() if k not in slow} for r in outs[1]
    ]


@pytest.mark.parametrize(
    "args,needs",
    [
        ([], "plant.variation = 'none'"),
        (["--set", "plant.variation=none"], "controller.use_estimator = false"),
        (["--set", "plant.kind=ur5", *(f"--set={s}" for s in EXACT)], "plant.kind = 'axis'"),
        ([*(f"--set={s}" for s in EXACT), "--grid", "rtt_s"], "expected KEY=V1,V2"),
        ([*(f"--set={s}" for s in EXACT), "--grid", "loss=0:0.2:x"], "A:B:N"),
    ],
)
def test_cli_errors_are_one_line(args: list[str], needs: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("npcs analyze: error: ") and needs in err
    assert "Traceback" not in err


def test_the_structured_products_equal_the_dense_ones() -> None:
    from npcs.analysis.mjls import _Sandwich

    spec = LoopSpec(T, (float(GAIN[0]), float(GAIN[1])), mode="predictor")
    loop = LiftedLoop(spec, LiftedLoop.needed_length(spec, 12, 12))
    rng = np.random.default_rng(7)
    for m in (loop.pre(12)[:, : loop.n], loop.pre(None)[:, : loop.n], loop.post):
        x = rng.standard_normal((m.shape[1], m.shape[1]))
        assert np.allclose(_Sandwich(m).apply(x), m @ x @ m.T, rtol=1e-12, atol=1e-12)


def test_interop_zero_delay_run_equals_python_control_and_round_trips() -> None:
    control = pytest.importorskip("control")
    from npcs import simulate
    from npcs.interop import closed_loop_statespace, plant_statespace

    zero = [f"network.{c}.delay.{k}" for c in ("forward", "feedback") for k in ("kind=constant", "base_s=0")]
    cfg = load_config(None, [*EXACT, "plant.noise_std=[0, 0]", "sim.duration_s=10", *zero])
    run = simulate(cfg)
    frame = run.to_pandas()
    assert frame.index.name == "t" and len(frame) == cfg.n_ticks
    assert np.array_equal(frame["x1"].to_numpy(), run.trace["x1"])
    resp = run.to_control()
    assert np.array_equal(resp.states[0], run.trace["x1"]) and np.array_equal(resp.inputs[0], run.trace["u"])
    t = frame.index.to_numpy()
    w, amp = 2 * np.pi * cfg.reference.frequency_hz, cfg.reference.amplitude_m
    ref = np.vstack([amp * np.sin(w * t), amp * w * np.cos(w * t)])
    loop = control.forced_response(closed_loop_statespace(cfg), T=t, U=ref, X0=[0.0, 0.0])
    assert np.max(np.abs(loop.outputs[0] - run.trace["x1"])) < 1e-9
    assert np.max(np.abs(loop.outputs[2] - run.trace["u"])) < 1e-9
    plant = plant_statespace(cfg)
    assert plant.dt == T and np.allclose(plant.A, [[1.0, T], [0.0, 1.0]])


def test_the_report_shows_the_analysis_of_the_paper_loop_made_exact(tmp_path) -> None:
    """npcs reproduce's analysis section: the boundaries per controller mode (the exact 47
    ticks without predictor, 120 with it), a stability map that agrees with the boundary
    where there is no loss, and nothing for a plant outside the analysis (the arm)."""
    from npcs.config import Config
    from npcs.report.analysis import analysis_section, paper_analysis
    from npcs.report.page import Page

    res = paper_analysis(Config(), [], full=False)
    assert res is not None
    assert res.boundary == {
        "with predictor": 120,
        "without predictor, paper's reading": 47,
        "without predictor, delayed LQR": 47,
    }
    for rtt, loss, stable, _rss in res.stability["without predictor, paper's reading"]:
        if loss == 0.0:
            assert stable == (rtt < 47 * T), rtt
    assert all(p[2] for p in res.stability["with predictor"])  # every map RTT is below 120 ticks
    page = Page("t")
    analysis_section(page, res)
    page.write(tmp_path)
    text = (tmp_path / "report.md").read_text()
    assert "47 ticks = 376 ms" in text and "120 ticks = 960 ms" in text
    assert paper_analysis(load_config(None, ["controller.tracking=servo"]), [], full=False) is None


def test_the_reports_analysis_in_a_process_of_its_own_is_the_same() -> None:
    """The report runs its analysis beside the figures, in a process of its own: what comes
    back (through JSON) is what the same function returns here. Bit for bit under the
    command line, where both processes run BLAS on one thread; this test process may run it
    on more (numpy was loaded before the command line's setting), whose sums round
    differently: the verdicts equal, the numbers to the solver's accuracy on the error's
    small block (GMRES holds the whole moment to 1e-10; the RSS is 1e-5 of it)."""
    from npcs.config import Config
    from npcs.report.analysis import paper_analysis
    from npcs.report.draw import analysis_aside

    delay = {"experiment": "delay", "value": 0.05, "label": "50 ms", "error": None, "rss": 2.4e-7}
    rows = [{**delay, "mean_rtt_s": np.float64(0.104), "seed": s} for s in range(2)]
    rows.append({"experiment": "loss", "value": 0.1, "label": "10 %", "error": None, "mean_rtt_s": 0.25})
    here = paper_analysis(Config(), rows, full=False)
    there = analysis_aside(Config(), rows, full=False).result()
    assert here is not None and there is not None
    assert (there.dt, there.margin_s, there.boundary) == (here.dt, here.margin_s, here.boundary)
    assert len(here.sweep) == 1 and here.sweep[0][2] is not None
    assert np.allclose(
        np.array(there.sweep, dtype=float), np.array(here.sweep, dtype=float), rtol=1e-9, atol=0
    )
    assert there.stability.keys() == here.stability.keys()
    for mode, pts in here.stability.items():
        assert [p[:3] for p in there.stability[mode]] == [p[:3] for p in pts]
        assert np.allclose([p[3] for p in there.stability[mode]], [p[3] for p in pts], rtol=1e-6, atol=0)
