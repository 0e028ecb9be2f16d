"""``recorder``: write ROS 2 topics to an MCAP bag, as ``ros2 bag record`` would.

ros2cli and rosbag2 are not available from PyPI, so this node does the part
of ``ros2 bag record`` the project needs, with :class:`carry_follower.io.bag.BagWriter`:

* ``topics`` empty: record every topic in the graph (hidden ones only with
  ``include_hidden``), polling ``get_topic_names_and_types`` every
  ``discovery_period`` seconds and subscribing to new topics;
* ``topics`` given: record those; a parallel ``types`` array lets them be
  subscribed before any publisher exists, otherwise each is subscribed once
  it shows up in the graph.

Messages are taken with ``raw=True`` and written as the CDR bytes that
arrived (no re-serialization), with publish time = the sender's source
timestamp and log time = the time the message reached this process (the
middleware's reception timestamp), or this node's clock when it is on sim
time (``use_sim_time``) or the reception time is not known.

The messages are taken in batches: every ``take_period`` seconds (0.02) a
timer takes all that each subscription holds, straight from its handle;
the executor never waits on the subscriptions themselves (their callback
group keeps them out of its wait set).  A wake of rclpy's
``SingleThreadedExecutor`` costs a few hundred microseconds of Python
(its wait set is rebuilt each time); one wake per message made the
recorder the costliest process of a run (about half a core at the ~800
messages/s of a realtime drive), one wake per batch costs a fraction of
that (``benchmarks/bench_recorder.py``).  The batched subscriptions have
no QoS event handlers either: with them rmw_fastrtps woke the wait once
per message all the same.  rclpy's default handler warned of a publisher
whose QoS the subscription cannot match; the recorder's discovery makes
that check itself (rosbag2's rule: a best-effort offer on a topic
subscribed reliable, whose messages are then not recorded) and warns
once per topic.  ``take_period`` 0 takes each message in its own
callback, as the executor delivers it, with rclpy's default handlers.  The requested QoS follows rosbag2's rule: reliable only if every
publisher offers reliable, transient_local only if every publisher offers
it, keep-last ``queue_depth``; with no publisher known yet, reliable/volatile
(best-effort for ``/clock``), revised once publishers appear.

Ctrl-C and SIGTERM end the spin (``carry_follower.ros.spin.run_node``, the
entry point of every node); the recorder then takes what its readers still
hold until nothing has come for 0.3 s (at most 3 s; a second signal cuts
it short), and the node is destroyed, which closes the bag, so the file
gets its summary and ``metadata.yaml``.
"""

from __future__ import annotations

import functools
import sys
import time
from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType, ROSClock
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.subscription import Subscription

from carry_follower.io.bag import (
    BagWriter,
    get_message_class,
    msg_definition_text,
    normalize_type_name,
    qos_profile_dict,
    qos_profiles_yaml,
)
from carry_follower.params import ParameterError
from carry_follower.ros.spin import run_node, spin_until_quiet

#: Topics whose publishers are best-effort by convention; subscribed
#: best-effort until the actual offers are known.
BEST_EFFORT_BY_DEFAULT = frozenset({"/clock"})


@dataclass(frozen=True)
class RecorderSettings:
    """The recorder's parameters, validated as a whole."""

    output: str
    topics: tuple[str, ...] = ()
    types: tuple[str, ...] = ()
    discovery_period: float = 0.5
    queue_depth: int = 1000
    include_hidden: bool = False
    take_period: float = 0.02

    def __post_init__(self) -> None:
        if not self.output:
            raise ParameterError("output = '': must name a .mcap file or a bag directory")
        if self.types and len(self.types) != len(self.topics):
            raise ParameterError(
                f"types = {list(self.types)!r}: must be empty or have one entry per topic "
                f"({len(self.topics)} topics)")
        for topic in self.topics:
            if not isinstance(topic, str) or not topic:
                raise ParameterError(f"topics = {list(self.topics)!r}: entries must be "
                                     "non-empty topic names")
        for type_name in self.types:
            if type_name:
                try:
                    normalize_type_name(type_name)
                except ValueError as exc:
                    raise ParameterError(f"types: {exc}") from None
        if len(set(self.topics)) != len(self.topics):
            raise ParameterError(f"topics = {list(self.topics)!r}: names must be unique")
        if not 0.05 <= self.discovery_period <= 10.0:
            raise ParameterError(
                f"discovery_period = {self.discovery_period}: must be in [0.05, 10] s")
        if not 1 <= self.queue_depth <= 100_000:
            raise ParameterError(f"queue_depth = {self.queue_depth}: must be in [1, 100000]")
        if not 0.0 <= self.take_period <= 1.0:
            raise ParameterError(f"take_period = {self.take_period}: must be in [0, 1] s")

    @property
    def discover_all(self) -> bool:
        return not self.topics


def qos_to_dict(qos: QoSProfile) -> dict[str, Any]:
    """A QoS profile (e.g. a publisher's offer) in rosbag2's YAML form."""
    return qos_profile_dict(
        history=qos.history, depth=qos.depth, reliability=qos.reliability,
        durability=qos.durability, deadline_ns=qos.deadline.nanoseconds,
        lifespan_ns=qos.lifespan.nanoseconds, liveliness=qos.liveliness,
        liveliness_lease_duration_ns=qos.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=qos.avoid_ros_namespace_conventions)


def request_qos(topic: str, offers: list[QoSProfile], depth: int) -> QoSProfile:
    """The subscription QoS that matches every offer (rosbag2's adapt_request_to_offers)."""
    if offers:
        reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offers)
        latched = all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offers)
    else:
        reliable = topic not in BEST_EFFORT_BY_DEFAULT
        latched = False
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class _TakenByTheRecorder(ReentrantCallbackGroup):
    """The recorded subscriptions' group: the executor runs the QoS event
    handlers of its members, never their subscriptions, which it then
    leaves out of its wait set; the recorder takes their messages on its
    own timer (``Recorder._take_all``)."""

    def can_execute(self, entity) -> bool:
        return not isinstance(entity, Subscription)


def is_hidden(topic: str) -> bool:
    return any(part.startswith("_") for part in topic.split("/"))


def default_output() -> str:
    """``rosbag2_YYYY_MM_DD-HH_MM_SS``, the name ``ros2 bag record`` picks."""
    return time.strftime("rosbag2_%Y_%m_%d-%H_%M_%S")


class _Recording:
    """One recorded topic: its subscription and what is known of it."""

    __slots__ = ("topic", "type_name", "subscription", "qos", "provisional", "in_bag",
                 "warned")

    def __init__(self, topic: str, type_name: str) -> None:
        self.topic = topic
        self.type_name = type_name
        self.subscription = None
        self.qos: QoSProfile | None = None
        self.provisional = True     # subscribed before any publisher was known
        self.in_bag = False         # schema/channel written
        self.warned = False         # an offer it cannot match was reported


class Recorder(Node):
    """Record topics to an MCAP bag; see the module docstring.

    ``message_info=False`` takes each message in its own callback without
    its info, so the publish time written is the log time: for an
    in-process lockstep run on rclpy's ``EventsExecutor``, which fails on
    subscriptions that ask for the message info (``SystemError``), and
    where the sender's wall-clock source timestamp would not match sim-time
    log times anyway.  It needs ``take_period`` 0 (the ``EventsExecutor``
    does not go by callback groups).

    ``taken_by_owner=True``: no executor spins the node; its owner calls
    :meth:`take_pending`, which takes what every subscription holds, each
    message logged at the node's clock then, without its info
    (``take_period`` is not used).  The lockstep runner does so after each
    tick, before the next ``/clock``: the log times are those of the
    delivery one by one, the messages of a tick grouped by topic, at
    about a tenth of the delivery's cost.
    """

    def __init__(self, message_info: bool = True, taken_by_owner: bool = False,
                 **kwargs: Any) -> None:
        super().__init__("recorder", **kwargs)
        self._message_info = bool(message_info) and not taken_by_owner
        #: the node's owner takes what the subscriptions hold
        #: (:meth:`take_pending`) and spins it with no executor
        self.taken_by_owner = bool(taken_by_owner)
        self.settings = self._read_parameters()
        if not (self._message_info or taken_by_owner) \
                and self.settings.take_period > 0:
            raise ParameterError(
                f"take_period = {self.settings.take_period}: must be 0 for a "
                "recorder without message info (each message in its own callback)")
        self._batched = self.settings.take_period > 0 and not taken_by_owner
        self._group = _TakenByTheRecorder() if self._batched else None
        self._recordings: dict[str, _Recording] = {}
        self._counts: dict[str, int] = {}
        self._wanted: dict[str, str] = {}      # explicit topic -> type ('' = from graph)
        self._failed: set[str] = set()
        self._listeners: dict[str, list] = {}
        self._closed = False

        for i, name in enumerate(self.settings.topics):
            topic = self.resolve_topic_name(name)
            self._wanted[topic] = self.settings.types[i] if self.settings.types else ""

        self._writer = BagWriter(self.settings.output)
        self._log_clock = self.get_clock()
        self.get_logger().info(
            f"recording to {self._writer.path} "
            + ("(all topics)" if self.settings.discover_all
               else f"topics {sorted(self._wanted)}"))

        for topic, type_name in self._wanted.items():
            if type_name:
                self._start(topic, normalize_type_name(type_name))
        # Discovery runs on the steady clock: under use_sim_time a ROS-clock
        # timer would not fire before the first /clock message.
        self._discovery_timer = self.create_timer(
            self.settings.discovery_period, self._discover,
            clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._take_timer = None
        if self._batched:
            self._take_timer = self.create_timer(
                self.settings.take_period, self._take_all,
                clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._discover()

    # -- parameters ------------------------------------------------------------

    def _read_parameters(self) -> RecorderSettings:
        def ro(description: str, **extra: Any) -> ParameterDescriptor:
            return ParameterDescriptor(description=description, read_only=True, **extra)

        output = self.declare_parameter(
            "output", "", ro("Bag to write: a path ending in .mcap is a bare MCAP file, "
                             "anything else a rosbag2 directory; '' = rosbag2_<date-time>"))
        # String arrays are declared with dynamic typing only because rclpy
        # types an empty list ('-p topics:=[]') as BYTE_ARRAY and would reject
        # it; the value is checked to be a list of strings below.
        topics = self.declare_parameter(
            "topics", [], ro("Topics to record; empty = every topic in the graph",
                             type=ParameterType.PARAMETER_STRING_ARRAY,
                             dynamic_typing=True))
        types = self.declare_parameter(
            "types", [], ro("Message types parallel to 'topics' (pkg/msg/Type, '' = take "
                            "it from the graph); lets a topic be subscribed before any "
                            "publisher exists",
                            type=ParameterType.PARAMETER_STRING_ARRAY,
                            dynamic_typing=True))
        period = self.declare_parameter(
            "discovery_period", 0.5, ro(
                "Seconds between graph polls for new topics and publishers",
                floating_point_range=[FloatingPointRange(from_value=0.05, to_value=10.0)]))
        depth = self.declare_parameter(
            "queue_depth", 1000, ro(
                "Subscription queue depth (keep last)",
                integer_range=[IntegerRange(from_value=1, to_value=100_000, step=1)]))
        hidden = self.declare_parameter(
            "include_hidden", False, ro("Also record hidden topics (a name part "
                                        "starting with '_') when discovering"))
        take = self.declare_parameter(
            "take_period", 0.02, ro(
                "Seconds between the takes of what every subscription holds (one "
                "executor wake per batch); 0 = each message in its own callback "
                "(one wake per message)",
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)]))

        def strings(param: Any) -> tuple[str, ...]:
            value = param.value
            if value is None:
                return ()
            if isinstance(value, str) or not all(isinstance(v, str) for v in value):
                raise ParameterError(
                    f"{param.name} = {value!r}: must be an array of strings")
            return tuple(value)

        return RecorderSettings(
            output=output.value or default_output(), topics=strings(topics),
            types=strings(types), discovery_period=float(period.value),
            queue_depth=int(depth.value), include_hidden=bool(hidden.value),
            take_period=float(take.value))

    # -- subscriptions -----------------------------------------------------------

    def _offers(self, topic: str) -> list[QoSProfile]:
        return [info.qos_profile for info in self.get_publishers_info_by_topic(topic)]

    def _start(self, topic: str, type_name: str) -> None:
        """Subscribe to ``topic`` (idempotent)."""
        if topic in self._recordings or topic in self._failed:
            return
        try:
            msg_class = get_message_class(type_name)
            msg_definition_text(type_name)   # fail now, not in the first callback
        except (ImportError, LookupError, ValueError, AttributeError) as exc:
            self._failed.add(topic)
            self.get_logger().warning(f"not recording {topic} [{type_name}]: {exc}")
            return
        rec = _Recording(topic, type_name)
        offers = self._offers(topic)
        rec.provisional = not offers
        self._recordings[topic] = rec
        self._counts.setdefault(topic, 0)
        self._subscribe(rec, msg_class, offers)
        if offers:
            self._add_to_bag(rec, offers)

    def _subscribe(self, rec: _Recording, msg_class: type, offers: list[QoSProfile]) -> None:
        rec.qos = request_qos(rec.topic, offers, self.settings.queue_depth)
        callback = (functools.partial(self._record, rec.topic)
                    if self._message_info
                    else functools.partial(self._on_message_only, rec.topic))
        extra: dict[str, Any] = {}
        if self._batched:
            extra = dict(callback_group=self._group,
                         event_callbacks=SubscriptionEventCallbacks(
                             use_default_callbacks=False))
        rec.subscription = self.create_subscription(
            msg_class, rec.topic, callback, rec.qos, raw=True, **extra)
        self.get_logger().info(
            f"subscribed to {rec.topic} [{rec.type_name}] "
            f"{rec.qos.reliability.name.lower()}/{rec.qos.durability.name.lower()}"
            + (" (no publisher yet)" if not offers else ""))

    def _add_to_bag(self, rec: _Recording, offers: list[QoSProfile]) -> None:
        if rec.in_bag:
            return
        offered = qos_profiles_yaml([qos_to_dict(q) for q in offers]) if offers else ""
        self._writer.add_topic(rec.topic, rec.type_name, offered)
        rec.in_bag = True

    def _revise(self, rec: _Recording) -> None:
        """A topic subscribed before its publishers were known: once they are,
        re-subscribe if the first guess cannot match them (a best-effort
        offer) or misses latched data (all offers transient_local, nothing
        received yet)."""
        offers = self._offers(rec.topic)
        if not offers:
            return
        rec.provisional = False
        wanted = request_qos(rec.topic, offers, self.settings.queue_depth)
        incompatible = (rec.qos.reliability == ReliabilityPolicy.RELIABLE
                        and wanted.reliability != ReliabilityPolicy.RELIABLE)
        latched = (wanted.durability == DurabilityPolicy.TRANSIENT_LOCAL
                   and rec.qos.durability != DurabilityPolicy.TRANSIENT_LOCAL
                   and self._counts.get(rec.topic, 0) == 0)
        if incompatible or latched:
            self.destroy_subscription(rec.subscription)
            self._subscribe(rec, get_message_class(rec.type_name), offers)
        if not rec.in_bag:
            self._add_to_bag(rec, offers)

    def _check_offers(self, rec: _Recording) -> None:
        """Warn (once) of a best-effort publisher on a topic subscribed
        reliable: the middleware does not match them, so its messages are
        not recorded.  (The batched subscriptions have no QoS event handler
        to say so.)"""
        if rec.warned or rec.qos.reliability != ReliabilityPolicy.RELIABLE:
            return
        for info in self.get_publishers_info_by_topic(rec.topic):
            if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT:
                rec.warned = True
                self.get_logger().warning(
                    f"{rec.topic}: publisher {info.node_namespace.rstrip('/')}/"
                    f"{info.node_name} offers best_effort, subscribed reliable: "
                    "its messages are not recorded")
                return

    def _discover(self) -> None:
        if self._closed:
            return
        for rec in list(self._recordings.values()):
            if rec.provisional:
                self._revise(rec)
            elif self._batched:
                self._check_offers(rec)
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recordings or topic in self._failed or not types:
                continue
            if self.settings.discover_all:
                if is_hidden(topic) and not self.settings.include_hidden:
                    continue
            elif topic not in self._wanted:
                continue
            if len(types) > 1:
                self.get_logger().warning(
                    f"{topic} has several types {types}; recording {types[0]}")
            self._start(topic, normalize_type_name(types[0]))

    # -- messages ----------------------------------------------------------------

    def _on_message_only(self, topic: str, data: bytes) -> None:
        self._record(topic, data, None)

    def take_pending(self) -> int:
        """Take and record every message the subscriptions hold, topic by
        topic, each logged at this node's clock now; the number taken.  For
        an owner that calls it (``taken_by_owner``), e.g. the lockstep
        runner after each tick: a message taken so costs about a tenth of
        its delivery by the ``EventsExecutor``."""
        return self._take_all(with_info=False)

    def _take_all(self, with_info: bool = True) -> int:
        """Take and record every message the subscriptions hold (the batch
        timer's callback); the number taken.  ``take_message`` on the
        subscription's handle is what rclpy's executors call to take."""
        if self._closed:
            return 0
        taken = 0
        for rec in list(self._recordings.values()):
            sub = rec.subscription
            if sub is None:
                continue
            handle = sub.handle
            with handle:
                while True:
                    got = handle.take_message(sub.msg_type, True)
                    if got is None:
                        break
                    self._record(rec.topic, got[0],
                                 got[1] if with_info else None)
                    taken += 1
        return taken

    def _record(self, topic: str, data: bytes, info: dict | None) -> None:
        if self._closed:
            return
        rec = self._recordings[topic]
        if not rec.in_bag:
            # Subscribed before any publisher was known: the sender exists now.
            self._add_to_bag(rec, self._offers(topic))
        if info:
            source = info.get("source_timestamp")
            received = None if self._sim_time() else info.get("received_timestamp")
        else:
            source = received = None
        log = received if received else self._now_ns()
        self._writer.write(topic, data, log, publish_time_ns=source if source else log)
        self._counts[topic] += 1
        listeners = self._listeners.get(topic)
        if listeners is not None:
            for listener in listeners:
                listener(data)

    def add_listener(self, topic: str, listener) -> None:
        """Call ``listener(cdr_bytes)`` with every message of ``topic`` once
        it is written: an in-process consumer of the recorded stream (the
        lockstep run's summary) reads it from here rather than taking each
        message a second time from a subscription of its own."""
        self._listeners.setdefault(self.resolve_topic_name(topic), []).append(listener)

    def _sim_time(self) -> bool:
        clock = self._log_clock
        return isinstance(clock, ROSClock) and clock.ros_time_is_active

    def _now_ns(self) -> int:
        """This node's clock in ns: ``Clock.now()`` without the ``Time``
        object it builds (every recorded message asks)."""
        handle = self._log_clock.handle
        with handle:
            return handle.get_now().nanoseconds

    # -- state and shutdown ------------------------------------------------------

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, per topic (topics subscribed to, even at 0)."""
        return dict(self._counts)

    @property
    def unmatched_topics(self) -> set[str]:
        """Topics with a publisher the subscription cannot match (reported
        by the discovery, see ``_check_offers``)."""
        return {t for t, r in self._recordings.items() if r.warned}

    @property
    def bag_path(self):
        return self._writer.path

    @property
    def recorded_topics(self) -> dict[str, str]:
        """Topic -> type of every topic subscribed to."""
        return {t: r.type_name for t, r in self._recordings.items()}

    def drain(self, spin_once, quiet_s: float = 0.3, limit_s: float = 3.0,
              cut=lambda: False) -> int:
        """Take the messages the readers still hold: ``spin_once()`` until
        none has come for ``quiet_s`` (at most ``limit_s``, or until
        ``cut()``); the number taken.  Run after the stop signal, before
        the bag closes: what a sender published last before it stopped
        (the controller's zero torque) may have reached this process, and
        been acknowledged, without being taken yet."""
        def taken() -> int:
            return sum(self._counts.values())
        before = taken()
        spin_until_quiet(spin_once, taken, quiet_s, limit_s, cut)
        return taken() - before

    def close(self) -> None:
        """Stop recording and finish the bag (idempotent)."""
        if self._closed:
            return
        if self._batched and self.context.ok():
            self._take_all()     # what came since the last batch
        elif self.taken_by_owner and self.context.ok():
            self.take_pending()
        self._closed = True
        for timer in (self._discovery_timer, self._take_timer):
            try:
                if timer is not None:
                    timer.cancel()
            except Exception:  # noqa: BLE001 - context may already be shut down
                pass
        try:
            # Topics subscribed to but never heard from are listed all the same.
            for rec in self._recordings.values():
                if not rec.in_bag:
                    self._writer.add_topic(rec.topic, rec.type_name, "")
                    rec.in_bag = True
        finally:
            self._writer.close()
        text = (f"bag {self._writer.path} closed: {sum(self._counts.values())} messages "
                f"{dict(sorted(self._counts.items()))}")
        if self.context.ok():
            self.get_logger().info(text)
        else:
            # After a signal the context is shut down and /rosout is gone.
            print(f"[recorder] {text}", file=sys.stderr)

    #: closing the bag is work to finish, not a teardown to bound
    #: (``carry_follower.ros.spin``)
    teardown_timeout_s = None

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    # SIGINT and SIGTERM end the spin; destroy_node then closes the bag.
    return run_node(Recorder, "recorder", args,
                    startup_errors=(ParameterError, OSError))


if __name__ == "__main__":
    sys.exit(main())
