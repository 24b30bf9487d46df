"""The topic table: every key expression of the rig, its type, publisher, default rate and frame.

This table is the contract between services (docs/protocol.md is generated from it and checked
by a test). Rates are defaults; the config can change them.
"""

from __future__ import annotations

from dataclasses import dataclass

# The keys, to be referenced by these names (services and tools never spell a key out).
CLOCK = "rig/clock"
VEHICLE_ODOM = "rig/vehicle/odom"
VEHICLE_IMU = "rig/vehicle/imu"
VEHICLE_CONTACT = "rig/vehicle/contact"
DECK_ODOM = "rig/deck/odom"
DECK_INFO = "rig/deck/info"
CAMERA_IMAGE = "rig/camera/image"
CAMERA_INFO = "rig/camera/info"
FLOW = "rig/flow"
FLOW_TRACKS = "rig/flow/tracks"
CONTROL_THRUST = "rig/control/thrust"
CONTROLLER_STATUS = "rig/controller/status"
DISTURBANCE_GUST = "rig/disturbance/gust"
GROUND_COMMAND = "rig/ground/command"
COMMAND_RESULT = "rig/ground/command_result"
EVENTS = "rig/events"
LINKS = "rig/links"
DIAGNOSTICS = "rig/diagnostics"
REJECTED = "rig/rejected"
LOCKSTEP_STEP = "rig/lockstep/step/*"
LOCKSTEP_ACK = "rig/lockstep/ack/*"
ALL = "rig/**"
LOCKSTEP_ALL = "rig/lockstep/**"
GROUND_ALL = "rig/ground/**"

# Runtime keys that are not topics: queryables and liveliness tokens (NAME appended where it ends in /).
PARAM = "rig/param/"  # each node's parameters and counters (rig.runtime.param_answer)
ALIVE = "rig/alive/"  # each node's liveliness token
STANDBY = "rig/standby/"  # a standby process's liveliness token (real time)
READY = "rig/ready"  # the supervisor's token once every service is up
RECORDER_FLUSH = "rig/recorder/flush"  # the recorder's flush queryable


@dataclass(frozen=True, slots=True)
class Topic:
    key: str
    type: str  # ROS 2 type name, pkg/msg/Type
    rate_hz: float  # default rate; 0 = on event
    frame: str
    description: str
    internal: bool = False  # runtime plumbing, not part of the service contract


TOPICS: tuple[Topic, ...] = (
    Topic(CLOCK, "rosgraph_msgs/msg/Clock", 100, "-",
          "Sim time published by the lockstep clock master (lockstep only)."),
    Topic(VEHICLE_ODOM, "nav_msgs/msg/Odometry", 120, "world_ned -> body_frd",
          "Ground-truth pose of the centre of mass (= camera centre) and velocity in world NED; "
          "angular velocity in body FRD."),
    Topic(VEHICLE_IMU, "sensor_msgs/msg/Imu", 240, "body_frd",
          "Gyro and accelerometer with white noise and constant bias; orientation from the attitude "
          "estimate (truth in simulation)."),
    Topic(VEHICLE_CONTACT, "rig_msgs/msg/Contact", 0, "world_ned",
          "Landing-gear contact with the deck (touchdown, lift-off) with the relative velocity at contact."),
    Topic(DECK_ODOM, "nav_msgs/msg/Odometry", 120, "world_ned -> deck_frd",
          "Deck surface pose and velocity in world NED; pose.position.z is the deck height z_G (eq 22)."),
    Topic(DECK_INFO, "rig_msgs/msg/DeckInfo", 1, "world_ned",
          "Bounds of the deck motion (|z_G''|max for the gain condition eq 26)."),
    Topic(CAMERA_IMAGE, "sensor_msgs/msg/Image", 30, "camera_optical",
          "Downward camera image, mono8, stamped at exposure time."),
    Topic(CAMERA_INFO, "sensor_msgs/msg/CameraInfo", 30, "camera_optical",
          "Camera intrinsics, one per image, same stamp."),
    Topic(FLOW, "rig_msgs/msg/OpticalFlow", 30, "world_ned",
          "Inertial average optical flow w of eq 6 (w = (v - v_deck)/h), stamped at the newer frame."),
    Topic(FLOW_TRACKS, "rig_msgs/msg/FlowTracks", 30, "camera_optical",
          "Vision: tracked points of the frame pair and their pixel displacement with the fit's inlier "
          "flags, same stamp as rig/flow (display only: the ground station draws them on the image)."),
    Topic(CONTROL_THRUST, "rig_msgs/msg/ThrustCommand", 15, "world_ned",
          "Thrust vector u of eq 5 with its magnitude and attitude set-point (yaw held)."),
    Topic(CONTROLLER_STATUS, "rig_msgs/msg/ControllerStatus", 15, "world_ned",
          "Phase, set-points, integral state, gain condition eq 26, position estimate eq 34."),
    Topic(DISTURBANCE_GUST, "geometry_msgs/msg/WrenchStamped", 50, "world_ned",
          "Optional wind gust (service wind-gust): a force (N, world NED; torque zero) the vehicle plant adds "
          "to its disturbance Delta of eq 2 from the delivery on."),
    Topic(GROUND_COMMAND, "rig_msgs/msg/GroundCommand", 0, "-",
          "Operator commands (hover, land, abort, resume, set, link)."),
    Topic(COMMAND_RESULT, "rig_msgs/msg/CommandResult", 0, "-",
          "Answer to each operator command by the service that handled it."),
    Topic(EVENTS, "rig_msgs/msg/Event", 0, "-",
          "Lifecycle events and alarms: phase changes, touchdown, restarts, warnings."),
    Topic(LINKS, "rig_msgs/msg/LinkState", 1, "-",
          "Link shaping in force (latency, jitter, drop, rate) and its counters."),
    Topic(DIAGNOSTICS, "rig_msgs/msg/InputStats", 1, "-",
          "Input validation counters of each service: messages received, delivered and rejected per "
          "topic and reason."),
    Topic(REJECTED, "rig_msgs/msg/Rejected", 0, "-",
          "Written by the recorder into rig.mcap, not published: every payload that does not decode with "
          "its topic's schema (or whose topic is not in this table), raw, with its topic, publisher and "
          "reason. The typed channels hold only messages that decode."),
    Topic(LOCKSTEP_STEP, "rig_msgs/msg/LockstepStep", 0, "-",
          "Lockstep: the clock master lets services act at a sim time.", internal=True),
    Topic(LOCKSTEP_ACK, "rig_msgs/msg/LockstepAck", 0, "-",
          "Lockstep: a service finished a step.", internal=True),
)

BY_KEY: dict[str, Topic] = {t.key: t for t in TOPICS}


def topic(key: str) -> Topic:
    try:
        return BY_KEY[key]
    except KeyError:
        raise KeyError(f"unknown topic {key!r}; known: {', '.join(sorted(BY_KEY))}") from None


def topic_for(key: str) -> Topic:
    """The table entry of a concrete key (entries may end in a one-chunk wildcard `*`)."""
    entry = BY_KEY.get(key)
    if entry is not None:
        return entry
    head, _, _ = key.rpartition("/")
    entry = BY_KEY.get(head + "/*")
    if entry is not None:
        return entry
    return topic(key)
