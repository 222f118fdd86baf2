"""Each rule of the loop exists once, and an edited rule never runs stale.

A copy of the package is made with its built rules, and every rule is mutated there, once:
each mutation is a line switched on at run time by a number. Importing the copy must notice
that the built module is older than its sources and rebuild it. Then, for each mutation, both
offline engines (and, for the channel's rules, the testbed's link emulator) must change, and
the two engines must still agree bit for bit: had a rule two copies, mutating one would change
one engine only. The runs are of the axis plant and, where MuJoCo is installed, of the arm (the
compiled loop of either plant calls the same rules).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import npcs

RULES = Path(npcs.__file__).resolve().parent / "rules"

# (number, file, anchor line, where, the line, what it changes)
MUTANTS = [
    (1, "channel.pxi", "        for i in range(ch.omegas.shape[0]):", "before", "if _MUT == 1: t = t + 0.5", "delay function"),
    (2, "channel.pxi", "    if ch.loss_kind == LOSS_BERNOULLI:", "before", "if _MUT == 2: u = 1.0 - u", "loss draw"),
    (3, "channel.pxi", "        ser = nbytes * 8.0 / ch.rate_bps", "before", "if _MUT == 3: nbytes = 2.0 * nbytes", "link rate"),
    (4, "compensator.pxi", "        if idx < 0:", "before", "if _MUT == 4: idx = idx + 1", "value for the tick"),
    (5, "controller.pxi", "    a_max = m + c.horizon - width + c.half", "before", "if _MUT == 5: a = a + 1", "window placement"),
    (6, "controller.pxi", "            c.buf[ax, j - c.base] = c.ov[ax, j - s]", "after", "if _MUT == 6: c.buf[ax, j - c.base] = 0.0", "inputs already sent"),
    (7, "estimator.pxi", "    theta[0] += g0 * err", "before", "if _MUT == 7: err = 1.01 * err", "RLS update"),
    (8, "predictor.pxi", "        model_step(f.integrator, &x1, &x2, u, t1, t2, t3, dt, h, p12, p22, g1, g2)", "before", "if _MUT == 8: u = 1.01 * u", "predictor"),
    (9, "plant.pxi", "    x2[0] = phi22 * v + g2 * w", "before", "if _MUT == 9: w = 1.01 * w", "plant step"),
    (10, "plant.pxi", "    return clamp_limit(u, limit)", "before", "if _MUT == 10: u = 1.01 * u", "ideal law"),
    (11, "metrics.pxi", "    neumaier(&mc.sq[0], &mc.sq[1], e2)", "before", "if _MUT == 11: e2 = 2.0 * e2", "metric accumulation"),
    (12, "plant.pxi", "        out[4 * ax + 3] = ps.up[ax]", "after", "if _MUT == 12: out[4 * ax + 3] = 0.0", "state packet samples"),
    (13, "predictor.pxi", "    return clamp_limit(u, L.limit)", "before", "if _MUT == 13: u = 1.01 * u", "servo law"),
    (14, "predictor.pxi", "    return z + dz", "before", "if _MUT == 14: dz = 1.01 * dz", "servo integral"),
    (15, "controller.pxi", "    x[0] = x[0] + k11 * n1 + k12 * n2", "before", "if _MUT == 15: n1 = 1.01 * n1", "Kalman correction"),
    (16, "controller.pxi", "            state = c.frow", "after", "if _MUT == 16: c.frow[0, 1] = 1.01 * c.frow[0, 1]", "filtered state used"),
]  # fmt: skip
"""(number, file, anchor line, before/after, inserted line, the rule). Each mutant must change
the runs (the paper's loop and a servo + Kalman loop, both in the digest) and change every
engine alike."""

SWITCH = """
cdef int _MUT = 0


def _set_mutant(int k):
    global _MUT
    _MUT = k
"""

DRIVER = textwrap.dedent(
    """
    import hashlib, json, sys
    import numpy as np
    from npcs import load_config, simulate
    from npcs.metrics import TIMING_KEYS
    from npcs.network.delay import SumOfSinesDelay
    from npcs.network.loss import BernoulliLoss
    from npcs.rules import _rules
    from npcs.testbed.link import LinkDirection

    SETS = ["sim.duration_s=8", "sim.eval_start_s=2", "network.forward.loss.kind=bernoulli",
            "network.forward.loss.rate=0.2", "network.feedback.rate_bps=12000", "network.feedback.queue_bytes=300"]
    SERVO = ["sim.duration_s=4", "sim.eval_start_s=1", "network.forward.loss.kind=bernoulli",
             "network.forward.loss.rate=0.2", "controller.tracking=servo", "controller.state_filter=kalman"]
    # the arm (its compiled loop drives the same rules), where MuJoCo is installed
    try:
        import mujoco  # noqa: F401
        RUNS = (SETS, SERVO, ["plant.kind=ur5", *SETS[2:], "sim.duration_s=2", "sim.eval_start_s=1"])
    except ImportError:
        RUNS = (SETS, SERVO)

    def digest(result, metrics_too):
        h = hashlib.sha256()
        for name in sorted(result.trace):
            h.update(np.ascontiguousarray(result.trace[name]).tobytes())
        if metrics_too:
            h.update(json.dumps({k: v for k, v in result.metrics.items() if k not in TIMING_KEYS},
                                sort_keys=True, default=str).encode())
        return h.hexdigest()

    def link():
        d = LinkDirection(rate_bps=2e4, queue_bytes=400, delay=SumOfSinesDelay(0.05, 0.04, 0.4, 20,
                          np.random.default_rng(1)), loss=BernoulliLoss(0.2, np.random.default_rng(2)))
        out = [d.admit(0.004 * k, 120) for k in range(400)]
        return [None if a is None else (a.due_s, a.delay_s) for a in out]

    out = {}
    for k in range(0, int(sys.argv[1]) + 1):
        _rules._set_mutant(k)
        res = {}
        for engine in ("compiled", "objects"):
            runs = [simulate(load_config(None, [*sets, f"sim.engine={engine}"])) for sets in RUNS]
            res[engine] = {"trace": "".join(digest(r, False) for r in runs),
                           "all": "".join(digest(r, True) for r in runs)}
        res["link"] = hashlib.sha256(json.dumps(link()).encode()).hexdigest()
        out[k] = res
    print(json.dumps(out))
    """
)


def _mutate(src: Path) -> None:
    for k, file, anchor, where, line, _ in MUTANTS:
        p = src / "npcs" / "rules" / file
        lines = p.read_text(encoding="utf-8").split("\n")
        hits = [i for i, x in enumerate(lines) if x == anchor]
        assert len(hits) == 1, f"mutant {k}: anchor not found once in {file}: {anchor!r}"
        i = hits[0]
        indent = anchor[: len(anchor) - len(anchor.lstrip())]
        lines.insert(i if where == "before" else i + 1, indent + line)
        p.write_text("\n".join(lines), encoding="utf-8")
    pyx = src / "npcs" / "rules" / "_rules.pyx"
    text = pyx.read_text(encoding="utf-8")
    pyx.write_text(text.replace('include "_hash.pxi"', 'include "_hash.pxi"\n' + SWITCH, 1), encoding="utf-8")


@pytest.fixture(scope="module")
def mutated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    if not (RULES / "_rules.pyx").is_file():
        pytest.skip("an installed wheel carries no rule sources to mutate")
    src = tmp_path_factory.mktemp("npcs-mutants") / "src"
    shutil.copytree(
        RULES.parent, src / "npcs", ignore=shutil.ignore_patterns("__pycache__", "*.c", "*.html", "build")
    )
    _mutate(src)
    env = {**os.environ, "PYTHONPATH": str(src)}
    p = subprocess.run(
        [sys.executable, "-c", DRIVER, str(len(MUTANTS))],
        capture_output=True,
        text=True,
        env=env,
        cwd=str(src),
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    # the copy held the built module of the unmutated sources: it must have been rebuilt
    assert "older than their sources; building them" in p.stderr, p.stderr[-500:]
    out: dict[str, dict[str, object]] = json.loads(p.stdout.strip().splitlines()[-1])
    return out


@pytest.mark.parametrize(("k", "what"), [(m[0], m[5]) for m in MUTANTS])
def test_a_mutated_rule_changes_every_engine_alike(mutated: dict, k: int, what: str) -> None:
    base, mut = mutated["0"], mutated[str(k)]
    assert base["compiled"] == base["objects"]  # the engines agree before
    assert mut["compiled"] == mut["objects"], f"{what}: the engines no longer agree: two copies of the rule"
    key = "all" if what == "metric accumulation" else "trace"
    assert mut["compiled"][key] != base["compiled"][key], f"{what}: the mutation changed nothing"
    if k in (1, 2, 3):  # the channel's rules: the link emulator's admissions change too
        assert mut["link"] != base["link"], what
