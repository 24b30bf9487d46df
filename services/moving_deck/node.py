"""moving-deck node: publishes the deck pose (eq 22 plus lateral motion) and its bounds."""

from __future__ import annotations

from protocol import frames
from protocol import messages as m
from protocol.schema_fields import from_config
from protocol.service_api import ServiceNode
from protocol.topics import DECK_INFO, DECK_ODOM
from services.moving_deck.config import DeckConfig


def setup(node: ServiceNode) -> None:
    motion = from_config(DeckConfig, node.cfg).motion()
    bounds = motion.bounds()
    odom_pub = node.publisher(DECK_ODOM)
    info_pub = node.publisher(DECK_INFO)

    def publish_odom() -> None:
        st = motion.state(node.elapsed())
        p, v = st.position, st.velocity
        odom_pub.publish(m.Odometry(
            header=m.Header(stamp=node.stamp(), frame_id=frames.WORLD), child_frame_id=frames.DECK,
            pose=m.PoseWithCovariance(pose=m.Pose(position=m.Point(x=p[0], y=p[1], z=p[2]))),
            twist=m.TwistWithCovariance(twist=m.Twist(linear=m.Vector3(x=v[0], y=v[1], z=v[2])))))

    def publish_info() -> None:
        info_pub.publish(m.DeckInfo(header=m.Header(stamp=node.stamp(), frame_id=frames.WORLD),
                                    max_vertical_acceleration=bounds.max_acceleration,
                                    max_vertical_velocity=bounds.max_velocity,
                                    max_vertical_displacement=bounds.max_displacement))

    node.timer("odom", publish_odom)
    node.timer("info", publish_info)
    node.on_params(lambda: {"bounds": bounds._asdict()})
