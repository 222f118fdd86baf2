"""A run as a ROS 2 bag in MCAP (``npcs export --mcap RUN_DIR``), with rosbags.

Topics, one message per tick, stamped with the run's time (from 0):

- ``/npcs/joint_states`` (``sensor_msgs/msg/JointState``): the arm's six joints (UR's ROS
  names), or the one-axis plant as one prismatic joint ``axis``;
- ``/npcs/tcp_pose``, ``/npcs/ideal_pose``, ``/npcs/reference_pose``
  (``geometry_msgs/msg/PoseStamped`` in ``frame_id`` ``base``): the tool centre point of the
  networked arm, of its ideal twin, and the reference; the orientation is the one the plant
  holds (tool pointing down). For the axis plant the position is ``(x1, 0, 0)``.

A run's trace keeps the TCP, not the joints: the joint states are the arm model's inverse
kinematics of the TCP path with the held orientation (``npcs.plants.ur5_model.arm_joint_path``,
one continuous branch from ``plant.ur.ik_seed_rad``), and the joint velocities map the TCP
velocity through the Jacobian. The servo holds the orientation to about 2e-3 rad, so these
are the simulated joints to that accuracy.

The bag is a rosbag2 directory (``metadata.yaml`` and one ``.mcap`` file) that ``ros2 bag
info`` and Foxglove read. ``pip install 'npcs[ros]'``.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UsageError

__all__ = ["export_mcap", "UR_JOINT_NAMES", "TOPICS"]

UR_JOINT_NAMES = (
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
)  # fmt: skip
"""The joints as UR's ROS description names them."""
TOPICS = {
    "/npcs/joint_states": "sensor_msgs/msg/JointState",
    "/npcs/tcp_pose": "geometry_msgs/msg/PoseStamped",
    "/npcs/ideal_pose": "geometry_msgs/msg/PoseStamped",
    "/npcs/reference_pose": "geometry_msgs/msg/PoseStamped",
}


def _read_run(run_dir: Path) -> tuple[Any, dict[str, np.ndarray]]:
    from .config import ConfigError, load_config
    from .result import read_trace

    if not (run_dir / "trace.parquet").is_file() or not (run_dir / "config.toml").is_file():
        raise UsageError(
            f"{run_dir}: not a run directory (no config.toml and trace.parquet; write one with --out)"
        )
    try:
        cfg = load_config(run_dir / "config.toml")
    except ConfigError as err:
        raise UsageError(f"{run_dir / 'config.toml'}: {err}") from None
    return cfg, read_trace(run_dir / "trace.parquet")


def _positions(trace: dict[str, np.ndarray], name: str, n_axes: int) -> np.ndarray:
    if n_axes == 1:
        out = np.zeros((len(trace[name]), 3))
        out[:, 0] = trace[name]
        return out
    return np.stack([trace[f"{name}_{a}"] for a in "xyz"], axis=1)


def _orientation() -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    from .plants.ur5_model import TOOL_DOWN

    x, y, z, w = Rotation.from_matrix(TOOL_DOWN).as_quat()
    return float(x), float(y), float(z), float(w)


def export_mcap(run_dir: str | Path, out: str | Path | None = None, *, force: bool = False) -> Path:
    """Write the run in ``run_dir`` as a rosbag2 MCAP bag at ``out`` (default ``RUN_DIR/bag``).

    Returns
    -------
    Path
        The bag's directory.
    """
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:  # pragma: no cover - rosbags comes with [ros] and [test]
        raise UsageError("--mcap needs rosbags (pip install 'npcs[ros]')") from None
    run = Path(run_dir)
    cfg, trace = _read_run(run)
    if cfg.plant.kind == "lti":
        raise UsageError(
            f"{run}: plant.kind 'lti': the bag's topics (joints, TCP poses) are the axis's and the arm's; "
            "read the run's trace.parquet (or RunResult.to_pandas()) instead"
        )
    bag = run / "bag" if out is None else Path(out)
    if bag.exists():
        if not force:
            raise UsageError(f"{bag} exists (give --force to replace it)")
        shutil.rmtree(bag)
    n_axes = 1 if "x1" in trace else 3
    t = np.asarray(trace["t"], dtype=float)
    actual = _positions(trace, "x1", n_axes)
    ideal = _positions(trace, "x1_ideal", n_axes)
    reference = _positions(trace, "r", n_axes)
    if n_axes == 1:
        names = ["axis"]
        q = actual[:, :1]
        qd = np.asarray(trace["x2"], dtype=float)[:, None]
    else:
        from .plants.ur5_model import arm_joint_path, geometric_jacobian, ur_model

        names = list(UR_JOINT_NAMES)
        q = arm_joint_path(actual, cfg)
        v = np.stack([trace[f"x2_{a}"] for a in "xyz"], axis=1)
        model = ur_model(cfg.plant.ur.model)
        qd = np.array(
            [
                np.linalg.solve(geometric_jacobian(qq, model), np.concatenate([vv, np.zeros(3)]))
                for qq, vv in zip(q, v, strict=True)
            ]
        )
    quat = _orientation()
    store = get_typestore(Stores.ROS2_HUMBLE)
    JointState = store.types["sensor_msgs/msg/JointState"]
    PoseStamped = store.types["geometry_msgs/msg/PoseStamped"]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    Pose = store.types["geometry_msgs/msg/Pose"]
    Point = store.types["geometry_msgs/msg/Point"]
    Quaternion = store.types["geometry_msgs/msg/Quaternion"]
    orientation = Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3])
    with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {
            topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in TOPICS.items()
        }
        for k in range(len(t)):
            ns = round(t[k] * 1e9)
            header = Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id="base")
            js = JointState(header=header, name=names, position=q[k].astype(np.float64),
                            velocity=qd[k].astype(np.float64), effort=np.zeros(0))  # fmt: skip
            writer.write(conns["/npcs/joint_states"], ns, store.serialize_cdr(js, JointState.__msgtype__))
            for topic, path in (
                ("/npcs/tcp_pose", actual),
                ("/npcs/ideal_pose", ideal),
                ("/npcs/reference_pose", reference),
            ):
                pose = Pose(
                    position=Point(x=float(path[k, 0]), y=float(path[k, 1]), z=float(path[k, 2])),
                    orientation=orientation,
                )
                msg = PoseStamped(header=header, pose=pose)
                writer.write(conns[topic], ns, store.serialize_cdr(msg, PoseStamped.__msgtype__))
    return bag


def register(sub: Any) -> None:
    """``npcs export``."""
    p = sub.add_parser("export", help="write a run (a directory from --out) as a ROS 2 bag in MCAP")
    p.add_argument(
        "run_dir", type=Path, metavar="RUN_DIR", help="a run written by npcs simulate/realtime --out"
    )
    p.add_argument(
        "--mcap", action="store_true", required=True, help="as a rosbag2 MCAP bag (the one format for now)"
    )
    p.add_argument("--out", type=Path, help="the bag's directory (default RUN_DIR/bag)")
    p.add_argument("--force", action="store_true", help="replace an existing bag")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: Any) -> int:
    bag = export_mcap(args.run_dir, args.out, force=args.force)
    n = sum(1 for _ in (bag).glob("*.mcap"))
    print(f"wrote {bag}/ ({n} MCAP file; topics {', '.join(TOPICS)})")
    return 0
