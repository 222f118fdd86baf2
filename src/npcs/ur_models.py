"""The UR arms npcs knows, read from the package's data file ``data/ur_models.toml``.

Kept free of numpy so the configuration can take each model's limits as its defaults
without loading the simulator. :mod:`npcs.plants.ur5_model` turns a model into arrays.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

__all__ = ["URModelData", "UR_MODEL_NAMES", "ur_model_data", "DATA_FILE"]

DATA_FILE = Path(__file__).with_name("data") / "ur_models.toml"
"""Where the models are kept (DH parameters, masses, limits; sources in its header)."""

UR_MODEL_NAMES = ("ur3", "ur5", "ur10", "ur3e", "ur5e", "ur10e", "ur16e")
"""The models of :data:`DATA_FILE`, CB3 series first."""

Six = tuple[float, float, float, float, float, float]
Three = tuple[float, float, float]


@dataclass(frozen=True)
class URModelData:
    """One UR arm: published kinematics, masses and limits, and npcs's defaults for it.

    Lengths in m, angles in rad, masses in kg, torques in N m, speeds in rad/s or m/s.
    """

    name: str
    series: str
    dh_d: Six
    dh_a: Six
    dh_alpha: Six
    link_mass: Six
    link_com: tuple[Three, Three, Three, Three, Three, Three]
    """Centre of mass of link i in DH frame i."""
    torque_limit: Six
    joint_speed: Six
    joint_range: tuple[float, float]
    reach: float
    """Published reach."""
    payload: float
    """Rated payload."""
    rtde_hz: float
    """Fastest RTDE rate of the controller."""
    reach_limit: float
    """The plant's largest TCP distance from the shoulder joint (npcs's default)."""
    centre: Three
    """Default reference centre (npcs's)."""
    amplitude: float
    """Default reference amplitude (npcs's)."""
    workspace_lower: Three
    workspace_upper: Three
    tcp_speed: float
    link_radius: Six
    """Radii of the cylinders that stand in for the links (an approximation)."""


def _six(v: list[float]) -> Six:
    if len(v) != 6:
        raise ValueError(f"{DATA_FILE}: expected 6 values, got {v}")
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]), float(v[4]), float(v[5]))


def _three(v: list[float]) -> Three:
    if len(v) != 3:
        raise ValueError(f"{DATA_FILE}: expected 3 values, got {v}")
    return (float(v[0]), float(v[1]), float(v[2]))


@cache
def _all() -> dict[str, URModelData]:
    raw = tomllib.loads(DATA_FILE.read_text(encoding="utf-8"))
    out: dict[str, URModelData] = {}
    for name, t in raw.items():
        coms = [_three(c) for c in t["link_com"]]
        if len(coms) != 6:
            raise ValueError(f"{DATA_FILE}: [{name}] link_com needs 6 rows")
        out[name] = URModelData(
            name=name,
            series=str(t["series"]),
            dh_d=_six(t["dh_d"]),
            dh_a=_six(t["dh_a"]),
            # quarter turns in the file: exact multiples of pi/2
            dh_alpha=_six([k * math.pi / 2 for k in t["dh_alpha"]]),
            link_mass=_six(t["link_mass"]),
            link_com=(coms[0], coms[1], coms[2], coms[3], coms[4], coms[5]),
            torque_limit=_six(t["torque_limit"]),
            joint_speed=_six(t["joint_speed"]),
            joint_range=(float(t["joint_range"][0]), float(t["joint_range"][1])),
            reach=float(t["reach"]),
            payload=float(t["payload"]),
            rtde_hz=float(t["rtde_hz"]),
            reach_limit=float(t["reach_limit"]),
            centre=_three(t["centre"]),
            amplitude=float(t["amplitude"]),
            workspace_lower=_three(t["workspace_lower"]),
            workspace_upper=_three(t["workspace_upper"]),
            tcp_speed=float(t["tcp_speed"]),
            link_radius=_six(t["link_radius"]),
        )
    return out


def ur_model_data(name: str) -> URModelData:
    """The data of model ``name`` (one of :data:`UR_MODEL_NAMES`)."""
    models = _all()
    if name not in models:
        raise KeyError(f"unknown UR model {name!r}; known: {', '.join(models)}")
    return models[name]
