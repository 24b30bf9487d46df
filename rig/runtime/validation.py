"""Input validation shared by every service: what a subscriber refuses, and why.

Every subscription of a service goes through the same chain, in this order; the first check that
fails names the rejection reason, the message is counted per topic and reason (Node.reject), logged
once per burst and never reaches the service:

1. `decode`      the payload is not a CDR message of the topic's type (the runtime, rig.runtime.node).
2. `duplicate`   the same (publisher, seq, publication time) was already seen on this topic: a
                 repeated delivery or a replayed packet (the runtime, real time, from the wire header;
                 a restarted publisher counts from 1 again with a new publication time and passes).
3. `non-finite`  a NaN or inf in any float field (all of them, covariances included; the topic's
                 policy may exempt fields whose NaN means "unknown").
4. content checks of the message type, stateless:
                 `out-of-range` (negative height, absurd thrust or position or rate, quality outside
                 0..1, unknown status), `not-unit` (a quaternion whose norm is not 1), `size` (image
                 data vs height * step, array lengths), `encoding` (unknown pixel format).
5. `future-stamp` the header stamp is later than the node's clock plus validation.future_tolerance.
6. `out-of-order` the header stamp is older than the last accepted message on this topic (ordered
                 topics: every stream; not events or command answers, which several processes stamp).
7. the service's own stateful check, if any (e.g. `mismatch`: an image whose size differs from the
   camera info the flow estimator was built from).

Rejections are published per service on rig/diagnostics (rig_msgs/InputStats) and answered by the
`rig/param/<service>` queryable; `rig top` shows them. Steps 3-5 are pure functions of the message
and the config (`content_reason`). The fuzzer (rig.tools.fuzz_payloads) does not use them: it knows what it broke
in each payload, and so which of these checks must refuse it.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol import messages as m
from protocol.schema_fields import from_config, schema_field
from protocol.stamps import to_ns
from protocol.topics import COMMAND_RESULT, CONTROLLER_STATUS, DIAGNOSTICS, EVENTS, LINKS

REASONS = ("decode", "duplicate", "non-finite", "out-of-range", "not-unit", "size", "encoding",
           "future-stamp", "out-of-order", "mismatch", "invalid", "callback-error", "flood", "foreign")

MAX_OTHERS = 64  # publishers other than a topic's own whose last stamp a validator keeps

BYTES_PER_PIXEL = {"mono8": 1, "8UC1": 1, "mono16": 2, "16UC1": 2, "rgb8": 3, "bgr8": 3, "rgba8": 4,
                   "bgra8": 4}


V = "validation"


@dataclass(frozen=True, slots=True)
class Limits:
    """Plausibility bounds: the validation.* schema fields (defaults equal the schema's) and two run-time
    fields that limits_from_config derives."""

    quaternion_tolerance: float = schema_field(V, 0.01)
    max_position: float = schema_field(V, 1e4)  # m
    max_speed: float = schema_field(V, 100.0)  # m/s
    max_rate: float = schema_field(V, 100.0)  # rad/s
    max_accel: float = schema_field(V, 1000.0)  # m/s^2 (IMU specific force)
    max_flow: float = schema_field(V, 100.0)  # 1/s
    max_deck_accel: float = schema_field(V, 100.0)  # m/s^2
    min_contact_height: float = schema_field(V, -0.1)  # m
    max_image_side: int = schema_field(V, 8192)  # px
    max_tracks: int = schema_field(V, 100_000)
    duplicates: bool = schema_field(V, True)
    future_tolerance_ns: int = 500_000_000  # validation.future_tolerance (s) in ns
    max_thrust: float = 30.0  # N: validation.thrust_margin x max(vehicle.thrust_max, controller.limits.max_thrust)


def limits_from_config(cfg: dict[str, Any]) -> Limits:
    if not cfg.get("validation"):
        return Limits()
    thrust_limit = max(float(cfg["vehicle"]["thrust_max"]), float(cfg["controller"]["limits"]["max_thrust"]))
    v = cfg["validation"]
    return from_config(Limits, cfg, future_tolerance_ns=round(float(v["future_tolerance"]) * 1e9),
                       max_thrust=float(v["thrust_margin"]) * thrust_limit)


# ------------------------------------------------------------------ non-finite floats
FloatCheck = Callable[[Any], str | None]
_FLOAT_TYPES = ("float32", "float64")


def _float_checker(cls: type[Any], allow: frozenset[str], prefix: str = "") -> FloatCheck | None:
    """A function returning the dotted name of the first non-finite float field of a message (None:
    all finite); None when the type has no float fields outside `allow`."""
    parts: list[FloatCheck] = []
    for fd in cls.__msgdef__.fields:
        name = prefix + fd.name
        if name in allow:
            continue
        if fd.is_message:
            sub = _float_checker(m.message_class(fd.type), allow, name + ".")
            if sub is None:
                continue
            if fd.array is None:
                def one(msg: Any, f: str = fd.name, sub: FloatCheck = sub) -> str | None:
                    return sub(getattr(msg, f))

                parts.append(one)
            else:
                def seq(msg: Any, f: str = fd.name, sub: FloatCheck = sub) -> str | None:
                    for item in getattr(msg, f):
                        bad = sub(item)
                        if bad:
                            return bad
                    return None

                parts.append(seq)
        elif fd.type in _FLOAT_TYPES:
            if fd.array is None:
                def scalar(msg: Any, f: str = fd.name, n: str = name) -> str | None:
                    return None if math.isfinite(getattr(msg, f)) else n

                parts.append(scalar)
            else:
                def floats(msg: Any, f: str = fd.name, n: str = name) -> str | None:
                    return None if all(map(math.isfinite, getattr(msg, f))) else n

                parts.append(floats)
    if not parts:
        return None

    def check(msg: Any) -> str | None:
        for part in parts:
            bad = part(msg)
            if bad:
                return bad
        return None

    return check


_FLOAT_CHECKERS: dict[tuple[str, frozenset[str]], FloatCheck | None] = {}


_FAST_FINITE: dict[tuple[str, frozenset[str]], Callable[[Any], bool]] = {}


def _sum_terms(cls: type[Any], allow: frozenset[str], var: str, prefix: str, depth: int) -> list[str]:
    """Python expressions whose sum is finite only if every float field is (NaN and inf propagate)."""
    terms: list[str] = []
    for fd in cls.__msgdef__.fields:
        name = prefix + fd.name
        if name in allow:
            continue
        path = f"{var}.{fd.name}"
        if fd.is_message:
            sub_cls = m.message_class(fd.type)
            if fd.array is None:
                terms += _sum_terms(sub_cls, allow, path, name + ".", depth)
            else:
                item = f"_i{depth}"
                inner = _sum_terms(sub_cls, allow, item, name + ".", depth + 1)
                if inner:
                    terms.append(f"sum({' + '.join(inner)} for {item} in {path})")
        elif fd.type in _FLOAT_TYPES:
            terms.append(f"sum({path})" if fd.array is not None else path)
    return terms


def _fast_finite(cls: type[Any], allow: frozenset[str]) -> Callable[[Any], bool]:
    """A generated check: True guarantees every float field is finite (a sum of finite values is never
    NaN, and inf only by overflow); False means "look closer" (the exact checker names the field)."""
    terms = _sum_terms(cls, allow, "msg", "", 0)
    if not terms:
        return lambda msg: True
    source = f"def fast(msg):\n    return _isfinite({' + '.join(terms)})\n"
    ns: dict[str, Any] = {"_isfinite": math.isfinite}
    exec(compile(source, f"<rig.runtime.validation finite {cls.__msgtype__}>", "exec"), ns)
    return ns["fast"]  # type: ignore[no-any-return]  # (the function compiled just above)


def nonfinite_field(msg: Any, allow: frozenset[str] = frozenset()) -> str | None:
    """Dotted name of the first NaN/inf float field of `msg` (fields in `allow` exempt), else None."""
    key = (msg.__msgtype__, allow)
    fast = _FAST_FINITE.get(key)
    if fast is None:
        fast = _FAST_FINITE[key] = _fast_finite(type(msg), allow)
    if fast(msg):
        return None
    if key not in _FLOAT_CHECKERS:
        _FLOAT_CHECKERS[key] = _float_checker(type(msg), allow)
    fn = _FLOAT_CHECKERS[key]
    return fn(msg) if fn is not None else None


# ------------------------------------------------------------------ content checks per type
_norm = math.hypot  # Euclidean norm of its arguments


def _unit(q: Any, lim: Limits) -> bool:
    return abs(_norm(q.x, q.y, q.z, q.w) - 1.0) <= lim.quaternion_tolerance


def _odometry(msg: Any, lim: Limits) -> str | None:
    p, tw = msg.pose.pose.position, msg.twist.twist
    if max(abs(p.x), abs(p.y), abs(p.z)) > lim.max_position:
        return "out-of-range"
    if _norm(tw.linear.x, tw.linear.y, tw.linear.z) > lim.max_speed:
        return "out-of-range"
    if _norm(tw.angular.x, tw.angular.y, tw.angular.z) > lim.max_rate:
        return "out-of-range"
    if not _unit(msg.pose.pose.orientation, lim):
        return "not-unit"
    return None


def _imu(msg: Any, lim: Limits) -> str | None:
    g, a = msg.angular_velocity, msg.linear_acceleration
    if _norm(g.x, g.y, g.z) > lim.max_rate or _norm(a.x, a.y, a.z) > lim.max_accel:
        return "out-of-range"
    # ROS convention: orientation_covariance[0] = -1 says "no orientation estimate".
    if msg.orientation_covariance[0] != -1.0 and not _unit(msg.orientation, lim):
        return "not-unit"
    return None


def _contact(msg: Any, lim: Limits) -> str | None:
    rv = msg.relative_velocity
    if not lim.min_contact_height <= msg.height <= lim.max_position:
        return "out-of-range"
    if _norm(rv.x, rv.y, rv.z) > lim.max_speed:
        return "out-of-range"
    return None


def _deck_info(msg: Any, lim: Limits) -> str | None:
    if not 0.0 <= msg.max_vertical_acceleration <= lim.max_deck_accel:
        return "out-of-range"
    if not 0.0 <= msg.max_vertical_velocity <= lim.max_speed:
        return "out-of-range"
    if not 0.0 <= msg.max_vertical_displacement <= lim.max_position:
        return "out-of-range"
    return None


def _flow(msg: Any, lim: Limits) -> str | None:
    w, wb = msg.w, msg.w_body
    if max(abs(w.x), abs(w.y), abs(w.z), abs(wb.x), abs(wb.y), abs(wb.z)) > lim.max_flow:
        return "out-of-range"
    if not 0.0 <= msg.quality <= 1.0 or msg.residual < 0.0:
        return "out-of-range"
    if msg.status not in (m.OpticalFlow.STATUS_OK, m.OpticalFlow.STATUS_DEGRADED, m.OpticalFlow.STATUS_FAILED):
        return "out-of-range"
    if to_ns(msg.stamp_prev) > to_ns(msg.header.stamp):
        return "out-of-range"
    return None


def _thrust(msg: Any, lim: Limits) -> str | None:
    u = msg.u
    if _norm(u.x, u.y, u.z) > lim.max_thrust or not 0.0 <= msg.thrust <= lim.max_thrust:
        return "out-of-range"
    if abs(msg.yaw) > 4 * math.pi:
        return "out-of-range"
    if not _unit(msg.attitude, lim):
        return "not-unit"
    return None


def _image(msg: Any, lim: Limits) -> str | None:
    bpp = BYTES_PER_PIXEL.get(msg.encoding)
    if bpp is None:
        return "encoding"
    if not (1 <= msg.width <= lim.max_image_side and 1 <= msg.height <= lim.max_image_side):
        return "size"
    if msg.step < msg.width * bpp or msg.step > lim.max_image_side * 8 or len(msg.data) != msg.step * msg.height:
        return "size"
    if msg.is_bigendian not in (0, 1):
        return "out-of-range"
    return None


def _camera_info(msg: Any, lim: Limits) -> str | None:
    if not (1 <= msg.width <= lim.max_image_side and 1 <= msg.height <= lim.max_image_side):
        return "size"
    k = msg.k
    if not (k[0] > 0.0 and k[4] > 0.0 and 0.0 <= k[2] <= msg.width and 0.0 <= k[5] <= msg.height):
        return "out-of-range"
    return None


def _tracks(msg: Any, lim: Limits) -> str | None:
    n = len(msg.x)
    if n > lim.max_tracks or not len(msg.y) == len(msg.dx) == len(msg.dy) == len(msg.inlier) == n:
        return "size"
    return None


CONTENT: dict[str, Callable[[Any, Limits], str | None]] = {
    "nav_msgs/msg/Odometry": _odometry,
    "sensor_msgs/msg/Imu": _imu,
    "rig_msgs/msg/Contact": _contact,
    "rig_msgs/msg/DeckInfo": _deck_info,
    "rig_msgs/msg/OpticalFlow": _flow,
    "rig_msgs/msg/ThrustCommand": _thrust,
    "sensor_msgs/msg/Image": _image,
    "sensor_msgs/msg/CameraInfo": _camera_info,
    "rig_msgs/msg/FlowTracks": _tracks,
}


@dataclass(frozen=True, slots=True)
class Policy:
    """How a topic is checked (the same for every subscriber; services add their own stateful check)."""

    finite: bool = True
    allow_nonfinite: frozenset[str] = frozenset()
    ordered: bool = True  # reject stamps older than the last accepted one


# Topics not listed get the default policy. Display-only or multi-publisher topics relax it.
POLICIES: dict[str, Policy] = {
    # Status fields such as flow_age are NaN before the first flow sample, the margin inf without a bound.
    CONTROLLER_STATUS: Policy(finite=False),
    # Several processes stamp events and command answers on their own clocks: no order between them.
    EVENTS: Policy(ordered=False),
    COMMAND_RESULT: Policy(ordered=False),
    DIAGNOSTICS: Policy(ordered=False),
    LINKS: Policy(ordered=False),
}


def policy(topic: str) -> Policy:
    return POLICIES.get(topic, Policy())


def content_reason(topic: str, msg: Any, lim: Limits) -> str | None:
    """Steps 3 and 4 of the chain: stateless, the same in every subscriber of `topic`."""
    pol = policy(topic)
    if pol.finite and nonfinite_field(msg, pol.allow_nonfinite):
        return "non-finite"
    check = CONTENT.get(msg.__msgtype__)
    return check(msg, lim) if check is not None else None


def stamp_of(msg: Any) -> int | None:
    header = getattr(msg, "header", None)
    return to_ns(header.stamp) if header is not None else None


class Validator:
    """The chain of one subscription (steps 3-7): call it with a decoded message, get a reason or None.

    `now` gives the node's clock (ns); `extra(msg)` is the service's stateful check, run last."""

    def __init__(self, topic: str, now: Callable[[], int], lim: Limits,
                 extra: Callable[[Any], str | None] | None = None) -> None:
        self.topic = topic
        self.now = now
        self.lim = lim
        self.extra = extra
        pol = policy(topic)
        self.ordered = pol.ordered
        self._finite = pol.finite
        self._allow = pol.allow_nonfinite
        self.last_stamp: int | None = None  # of the topic's own publisher (every one, in lockstep)
        self._others: dict[str | None, int] = {}  # last accepted stamp of each other publisher

    def __call__(self, msg: Any, own: bool = True, src: str | None = None) -> str | None:
        """own=False: `src` is a publisher other than the topic's own while that one is alive
        (rig.runtime.admission): its message must be in order with the stream and with its own earlier ones,
        and moves only the latter."""
        # content_reason(), inlined: this runs on every message of every subscription.
        if self._finite and nonfinite_field(msg, self._allow):
            return "non-finite"
        check = CONTENT.get(msg.__msgtype__)
        if check is not None:
            reason = check(msg, self.lim)
            if reason:
                return reason
        stamp = stamp_of(msg)
        if stamp is not None:
            if stamp > self.now() + self.lim.future_tolerance_ns:
                return "future-stamp"
            if self.ordered and self.last_stamp is not None and stamp < self.last_stamp:
                return "out-of-order"
            if self.ordered and not own and stamp < self._others.get(src, stamp):
                return "out-of-order"
        if self.extra is not None:
            reason = self.extra(msg)
            if reason:
                return reason
        if stamp is not None and self.ordered:
            if own:
                self.last_stamp = stamp
            else:
                others = self._others
                others.pop(src, None)
                others[src] = stamp
                if len(others) > MAX_OTHERS:
                    del others[next(iter(others))]  # the least recently accepted publisher
        return None


def validator(node: Any, topic: str, extra: Callable[[Any], str | None] | None = None) -> Validator:
    """The validation chain of `topic` for a service: node.subscribe(topic, cb, validate=validator(node, topic))."""
    return Validator(topic, node.now_ns, limits_from_config(node.cfg), extra)


# ------------------------------------------------------------------ duplicates (runtime)
class DuplicateFilter:
    """Recently seen (seq, publication time) per (topic, publisher), bounded in both directions."""

    def __init__(self, window: int = 4096, max_sources: int = 64) -> None:
        self.window = window
        self.max_sources = max_sources
        self._seen: OrderedDict[tuple[str, str], tuple[set[tuple[int, int]], deque[tuple[int, int]]]] = OrderedDict()

    def seen(self, key: str, src: str, seq: int, pub_ns: int) -> bool:
        """True when this (src, seq, pub_ns) was already offered on `key`; records it otherwise."""
        ident = (key, src)
        entry = self._seen.get(ident)
        if entry is None:
            entry = (set(), deque())
            self._seen[ident] = entry
            if len(self._seen) > self.max_sources:
                self._seen.popitem(last=False)  # forget the least recently active publisher
        else:
            self._seen.move_to_end(ident)
        ids, order = entry
        item = (seq, pub_ns)
        if item in ids:
            return True
        ids.add(item)
        order.append(item)
        if len(order) > self.window:
            ids.discard(order.popleft())
        return False
