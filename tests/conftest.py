"""Shared fixtures, and the gate for tests that change the host.

Tests marked ``root`` build network namespaces, TUN devices and veth links, or ask for
SCHED_FIFO: they change the machine they run on, so they run only when asked for, with
``python -m pytest --host-tests`` or ``NPCS_HOST_TESTS=1`` (``.ci/run`` asks). When asked
for, each still skips with a one-line reason if what it needs is missing: root, ``ip``,
``/dev/net/tun``, and for ``@pytest.mark.root(cross=True)`` the cross-traffic tools D-ITG
(``ITGSend``, ``ITGRecv``) and ``iperf3``.
"""

from __future__ import annotations

import os
import shutil

import pytest

from npcs.config import Config, load_config

HOST_ENV = "NPCS_HOST_TESTS"
CROSS_TOOLS = ("ITGSend", "ITGRecv", "iperf3")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--host-tests",
        action="store_true",
        default=False,
        help=f"run the tests that change the host (namespaces, TUN, SCHED_FIFO); or set {HOST_ENV}=1",
    )


def host_tests_enabled(config: pytest.Config) -> bool:
    return bool(config.getoption("--host-tests")) or os.environ.get(HOST_ENV, "") not in ("", "0")


def _missing_for_host() -> str | None:
    """Why the testbed cannot run here, or None."""
    from npcs.testbed.linux import TestbedUnavailable, check_available

    try:
        check_available()
    except TestbedUnavailable as err:
        return str(err)
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    enabled = host_tests_enabled(config)
    missing: str | bool | None = False  # computed once, only if a root test is collected
    for item in items:
        mark = item.get_closest_marker("root")
        if mark is None:
            continue
        if not enabled:
            item.add_marker(
                pytest.mark.skip(reason=f"changes the host's network: run with --host-tests or {HOST_ENV}=1")
            )
            continue
        if missing is False:
            missing = _missing_for_host()
        if missing:
            item.add_marker(pytest.mark.skip(reason=f"testbed: {missing}"))
            continue
        if mark.kwargs.get("cross"):
            absent = [t for t in CROSS_TOOLS if shutil.which(t) is None]
            if absent:
                item.add_marker(
                    pytest.mark.skip(
                        reason=f"cross traffic needs {', '.join(absent)} (Debian packages d-itg, iperf3)"
                    )
                )


@pytest.fixture
def quiet_constant() -> Config:
    """Perfect model: no noise, no parameter change, constant 125 ms each way, 20 s."""
    return load_config(
        None,
        [
            "sim.duration_s=20",
            "plant.variation=none",
            "plant.noise_std=[0, 0]",
            "network.forward.delay.kind=constant",
            "network.feedback.delay.kind=constant",
        ],
    )
