"""Every topic of the CC-ISAC graph with its message type and QoS: the one place they are named.

QoS policy (plain data here, so offline tools can read it without rclpy):

* ``SENSOR``: best effort, keep last 5, volatile. Full camera frames only: a lost
  frame is fine, the next one replaces it, and a slow subscriber must not stall the
  camera.
* ``STATE``: reliable, keep last 50, volatile. Everything a lost message would lose
  state for: truth (the echo synthesiser and evaluation need every instant),
  detections and crops (the VSI of that frame), VSI/ESI (MMFE history), MSI, beam
  decisions and resources (the record of the run). 50 messages is 1.7 s at 30 fps,
  enough to ride out a stalled subscriber without unbounded memory.
* ``DIAGNOSTICS``: reliable, keep last 10, volatile (``/diagnostics``, the ROS convention).
* ``CLOCK_QOS``: best effort, keep last 1, volatile: ``/clock``, what rclpy's time source subscribes with.

``/clock`` (:data:`CLOCK`) is named here but is not in :data:`ALL_TOPICS`, the recorded contract: as with
``ros2 bag record``, a recording does not hold it (under ``--clock lockstep`` every tick is a truth
stamp already, and the log times are simulated time), and ``ccisac-replay --clock`` makes it again from
the log times (docs/graph.md, "Clocks").

Run ``ccisac-topics`` to print the table.
"""

from __future__ import annotations

import enum
import json
import sys
from dataclasses import asdict, dataclass

from . import cli


class Reliability(enum.Enum):
    RELIABLE = "reliable"
    BEST_EFFORT = "best_effort"


class Durability(enum.Enum):
    VOLATILE = "volatile"
    TRANSIENT_LOCAL = "transient_local"


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as data (history is always keep-last ``depth``)."""

    name: str
    reliability: Reliability
    durability: Durability
    depth: int

    def to_rclpy(self):
        """The equivalent ``rclpy.qos.QoSProfile`` (imports rclpy on first use)."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.depth,
            reliability=(
                ReliabilityPolicy.RELIABLE
                if self.reliability is Reliability.RELIABLE
                else ReliabilityPolicy.BEST_EFFORT
            ),
            durability=(
                DurabilityPolicy.VOLATILE
                if self.durability is Durability.VOLATILE
                else DurabilityPolicy.TRANSIENT_LOCAL
            ),
        )


SENSOR = QosSpec("sensor", Reliability.BEST_EFFORT, Durability.VOLATILE, 5)
STATE = QosSpec("state", Reliability.RELIABLE, Durability.VOLATILE, 50)
DIAGNOSTICS = QosSpec("diagnostics", Reliability.RELIABLE, Durability.VOLATILE, 10)
CLOCK_QOS = QosSpec("clock", Reliability.BEST_EFFORT, Durability.VOLATILE, 1)
#: Reliable, keep last 1, transient local: what is published once and holds for the run (the camera's mounting
#: and frustum; tf2's static-broadcaster QoS), so a viewer or recorder that starts later still gets it.
LATCHED = QosSpec("latched", Reliability.RELIABLE, Durability.TRANSIENT_LOCAL, 1)


@dataclass(frozen=True)
class Topic:
    """One topic: its name, ROS message type (``pkg/msg/Type``), QoS and what it carries."""

    name: str
    msg_type: str
    qos: QosSpec
    publisher: str
    description: str

    @property
    def msg_class(self):
        """The Python message class (imports the ROS message package)."""
        import importlib

        pkg, _, cls = self.msg_type.split("/")
        return getattr(importlib.import_module(f"{pkg}.msg"), cls)


TRUTH = Topic(
    "/ccisac/truth",
    "nav_msgs/msg/Odometry",
    STATE,
    "scene_node",
    "UAV ground truth in bs_enu: position [m], attitude, velocity (twist in the uav body frame)",
)
TRUTH_CAMERA = Topic(
    "/ccisac/truth/camera",
    "sensor_msgs/msg/JointState",
    STATE,
    "scene_node",
    "UAV ground truth in the camera: in_view, normalised box, visible fraction, flight id, frame index",
)
IMAGE = Topic(
    "/ccisac/camera/image",
    "sensor_msgs/msg/Image",
    SENSOR,
    "camera_node",
    "full camera frame, rgb8 (optional, large)",
)
IMAGE_COMPRESSED = Topic(
    "/ccisac/camera/image/compressed",
    "sensor_msgs/msg/CompressedImage",
    SENSOR,
    "camera_node",
    "full camera frame, JPEG (optional)",
)
DETECTION = Topic(
    "/ccisac/camera/detection",
    "sensor_msgs/msg/JointState",
    STATE,
    "camera_node",
    "detector output, eq. (9): detected, x_c, y_c, w, h, score",
)
CROP = Topic(
    "/ccisac/camera/crop",
    "sensor_msgs/msg/Image",
    STATE,
    "camera_node",
    "UAV crop of eq. (10) resized to 64x64, rgb8",
)
VSI = Topic(
    "/ccisac/vsi",
    "sensor_msgs/msg/JointState",
    STATE,
    "v2eda_node",
    "visual sensing information: valid, theta [rad], phi [rad], score",
)
ESI = Topic(
    "/ccisac/bs/esi",
    "sensor_msgs/msg/JointState",
    STATE,
    "bs_node",
    "echo sensing information: valid, theta, phi [rad], radial velocity [m/s], range [m], SNR [dB]",
)
MSI = Topic(
    "/ccisac/bs/msi",
    "sensor_msgs/msg/JointState",
    STATE,
    "bs_node",
    "multimodal sensing information: valid, method, theta, phi [rad], fallback",
)
BEAM = Topic(
    "/ccisac/bs/beam",
    "sensor_msgs/msg/JointState",
    STATE,
    "bs_node",
    "beam decision per slot: level, m_h, m_v, beams scanned, phase, hit, stage",
)
RESOURCES = Topic(
    "/ccisac/bs/resources",
    "sensor_msgs/msg/JointState",
    STATE,
    "bs_node",
    "T_sens / T_comm [ms] per half-frame, paper numerology and 3GPP FR2 case D",
)
DIAGNOSTICS_TOPIC = Topic(
    "/diagnostics",
    "diagnostic_msgs/msg/DiagnosticArray",
    DIAGNOSTICS,
    "every node",
    "counters (received, published, rejected, fallbacks), stage latencies and config.* facts",
)
#: Key prefix of the configuration facts a node publishes with every ``/diagnostics`` status
#: (``node_runtime.Diagnostics.info``): what an evaluation of a recording cannot infer from the data topics.
CONFIG_KEY_PREFIX = "config."
#: bs_node's ``scan_mode`` (diffusive | posterior; read-only), so ``ccisac-eval`` tells MMFE's posterior-ordered
#: closed loop (``mmfe-posterior``) from the paper's I1 -> I4 scan.
CONFIG_SCAN_MODE_KEY = CONFIG_KEY_PREFIX + "scan_mode"

# --- spatial truth for viewers (docs/graph.md, "Spatial topics"; messages built by ccisac_msgs_py.spatial) ---
TF_CAMERA = Topic(
    "/ccisac/tf_static/camera",
    "geometry_msgs/msg/TransformStamped",
    LATCHED,
    "camera_node",
    "bs_enu -> camera_optical (REP 103 optical frame) from the world model, published once",
)
TF_UAV = Topic(
    "/ccisac/tf/uav",
    "geometry_msgs/msg/TransformStamped",
    STATE,
    "scene_node",
    "bs_enu -> uav from the truth of each frame (position [m], attitude), the truth's stamp",
)
CAMERA_INFO = Topic(
    "/ccisac/camera/camera_info",
    "sensor_msgs/msg/CameraInfo",
    SENSOR,
    "camera_node",
    "pinhole model of the full frames (K [px], no distortion), with each image: same stamp and frame_id",
)
CAMERA_FRUSTUM = Topic(
    "/ccisac/camera/frustum",
    "visualization_msgs/msg/MarkerArray",
    LATCHED,
    "camera_node",
    "camera frustum (LINE_LIST in camera_optical), published once",
)
DETECTION_BOX = Topic(
    "/ccisac/camera/detection_box",
    "visualization_msgs/msg/ImageMarker",
    SENSOR,
    "camera_node",
    "the detection's box as a POLYGON [px] on each published image (same stamp; REMOVE when none)",
)
BS_MARKERS = Topic(
    "/ccisac/bs/markers",
    "visualization_msgs/msg/MarkerArray",
    STATE,
    "bs_node",
    "per slot, in bs_enu: cells of the scanned beams, the chosen beam, VSI / ESI / MSI rays, ESI range, label",
)
#: The spatial topics: views of the records above for rviz / Foxglove (no decoder in convert.DECODERS).
SPATIAL_TOPICS: tuple[Topic, ...] = (TF_CAMERA, TF_UAV, CAMERA_INFO, CAMERA_FRUSTUM, DETECTION_BOX, BS_MARKERS)
#: The ROS transform topics (``tf2_msgs/msg/TFMessage``), published beside TF_CAMERA / TF_UAV where tf2_msgs is
#: installed (``spatial.tf_message_class``). Not in ALL_TOPICS (not subscribed: this venv has no tf2_msgs type
#: support); the recorder writes them into every recording from TF_UAV / TF_CAMERA instead (TF_RECORDED_AS).
TF = Topic("/tf", "tf2_msgs/msg/TFMessage", STATE, "scene_node", "bs_enu -> uav (where tf2_msgs is installed)")
TF_STATIC = Topic("/tf_static", "tf2_msgs/msg/TFMessage", LATCHED, "camera_node",
                  "bs_enu -> camera_optical (where tf2_msgs is installed)")
#: Contract transform topic -> the ROS transform topic the recorder also writes it on, as a one-transform
#: ``TFMessage`` (``spatial.tf_message_cdr``), same log time: a recording opens with ``/tf`` and ``/tf_static``
#: in rviz-style tools and tf2 readers, with or without tf2_msgs on the recording host.
TF_RECORDED_AS: dict[str, Topic] = {TF_UAV.name: TF, TF_CAMERA.name: TF_STATIC}

#: Simulated time (not recorded: module docstring). Under ``--clock lockstep`` scene_node publishes it (frame k's
#: capture time, once per frame and again while it waits), ``ccisac-replay --clock`` from the log times.
CLOCK = Topic(
    "/clock",
    "rosgraph_msgs/msg/Clock",
    CLOCK_QOS,
    "scene_node (lockstep), ccisac-replay --clock",
    "simulated time of the nodes with use_sim_time",
)

#: Every topic of the graph, in pipeline order (the recorded contract; /clock is not in it).
ALL_TOPICS: tuple[Topic, ...] = (
    TRUTH,
    TRUTH_CAMERA,
    IMAGE,
    IMAGE_COMPRESSED,
    DETECTION,
    CROP,
    VSI,
    ESI,
    MSI,
    BEAM,
    RESOURCES,
    DIAGNOSTICS_TOPIC,
    *SPATIAL_TOPICS,
)
_BY_NAME = {t.name: t for t in ALL_TOPICS}


def by_name(name: str) -> Topic:
    """The contract entry for a topic name; ``KeyError`` naming the known topics otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"topic {name!r} is not in the ccisac contract; known: {sorted(_BY_NAME)}") from None


def main(argv: list[str] | None = None) -> int:
    """``ccisac-topics``: print the topic contract (names, types, QoS)."""
    parser = cli.ArgumentParser(prog="ccisac-topics", description="Print the CC-ISAC topic contract.")
    parser.add_argument("--json", action="store_true", help="machine-readable output")
    args = parser.parse_args(argv)
    if args.json:
        rows = []
        for t in ALL_TOPICS:
            row = asdict(t)
            row["qos"] = {**asdict(t.qos), "reliability": t.qos.reliability.value, "durability": t.qos.durability.value}
            rows.append(row)
        json.dump(rows, sys.stdout, indent=2)
        print()
        return 0
    width = max(len(t.name) for t in ALL_TOPICS)
    for t in ALL_TOPICS:
        q = t.qos
        qos = f"{q.reliability.value:<11} depth {q.depth:<3}"
        print(f"{t.name:<{width}}  {t.msg_type:<38} {qos} {t.publisher:<12} {t.description}")
    q = CLOCK.qos
    print(f"(not recorded) {CLOCK.name} {CLOCK.msg_type} {q.reliability.value} depth {q.depth}: {CLOCK.description}, "
          f"from {CLOCK.publisher}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
