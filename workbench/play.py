"""`workbench play BAG`: a recorded ROS 2 bag published on its live topics, at its own pace, without ROS, so that a
site team can rehearse a live run and the tests can drive the live path end to end.

Each message goes out as the bytes the bag holds (the CDR a ROS 2 publisher sent) at its bag time scaled by
`1 / rate`. Latched topics (transient-local in the bag's QoS, or the topic map's /tf_static) are published once,
transient-local, so a subscriber that starts later still gets them; the others are reliable with a keep-last
history of 10, which best-effort and reliable subscribers both match. With `loop`, the bag plays again and again,
its header stamps moved on by the bag's span plus one message period each time, so stamps keep increasing.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import time
from collections import Counter
from pathlib import Path

from workbench.ros import DdsError
from workbench.ros import messages as m
from workbench.ros.bagfile import BagError, open_reader
from workbench.ros.dds import LATCHED, Participant, QosProfile, RawWriter

log = logging.getLogger("workbench.play")

PLAY_QOS = QosProfile(reliable=True, depth=10)


def _latched(connection: object, tf_static: str) -> bool:
    """Whether a bag connection was offered transient-local (a latched topic), or is the static transforms'."""
    profiles = getattr(getattr(connection, "ext", None), "offered_qos_profiles", None) or []
    if isinstance(profiles, str):  # older bags keep the profiles as YAML text
        return "transient_local" in profiles.lower() or "durability: 1" in profiles
    transient = any(getattr(p.durability, "name", "") == "TRANSIENT_LOCAL" for p in profiles)
    return transient or connection.topic == tf_static  # type: ignore[attr-defined]


def restamped(msg: object, offset_ns: int) -> object:
    """`msg` with its header stamp moved on by `offset_ns` (a message without a header is returned as it is)."""
    header = getattr(msg, "header", None)
    if header is None or offset_ns == 0:
        return msg
    t = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec) + offset_ns
    stamp = dataclasses.replace(header.stamp, sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
    return dataclasses.replace(msg, header=dataclasses.replace(header, stamp=stamp))


def play(
    bag: Path,
    participant: Participant,
    loop: bool = False,
    rate: float = 1.0,
    wait_s: float = 2.0,
    tf_static: str = "/tf_static",
    max_loops: int | None = None,
) -> Counter[str]:
    """Publish the bag (see the module doc); returns the messages published per topic. Until `wait_s` has passed
    or every topic has a subscriber, it waits before the first message, so that a run started just before it
    misses nothing."""
    if rate <= 0:
        raise BagError(f"--rate {rate}: must be positive")
    reader = open_reader(Path(bag))
    try:
        if not reader.is2:
            raise BagError(f"{bag}: a ROS 1 bag; play publishes ROS 2 bags (convert it with `rosbags-convert`)")
        writers: dict[str, RawWriter] = {}
        latched: set[str] = set()
        for conn in reader.connections:
            if conn.topic not in writers:
                is_latched = _latched(conn, tf_static)
                writers[conn.topic] = participant.writer(conn.topic, conn.msgtype, LATCHED if is_latched else PLAY_QOS)
                if is_latched:
                    latched.add(conn.topic)
        counts = Counter({c.topic: c.msgcount for c in reader.connections if c.topic not in latched})
        start_ns, span_ns = int(reader.start_time), int(reader.end_time - reader.start_time)
    finally:
        reader.close()
    if not counts or not any(counts.values()):
        raise BagError(f"{bag}: no messages to play")
    # Each loop starts one period of the busiest topic after the last one ended.
    period_ns = span_ns // max(1, max(counts.values()) - 1)
    _wait_for_subscribers(writers, wait_s)
    store = m.typestore(ros1=False)
    published: Counter[str] = Counter()
    t0 = time.monotonic()
    for n_loop in itertools.count():
        offset_ns = n_loop * (span_ns + period_ns)
        reader = open_reader(Path(bag))
        try:
            for conn, t, raw in reader.messages():
                if n_loop > 0 and conn.topic in latched:
                    continue
                delay = t0 + (offset_ns + t - start_ns) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                data = bytes(raw)
                if offset_ns:
                    msg = restamped(store.deserialize_cdr(data, conn.msgtype), offset_ns)
                    data = bytes(store.serialize_cdr(msg, conn.msgtype))
                writers[conn.topic].write(data)
                published[conn.topic] += 1
        except (BagError, DdsError):
            raise
        except Exception as e:
            raise BagError(
                f"{bag}: unreadable after {sum(published.values())} messages: {type(e).__name__}: {e}"
            ) from None
        finally:
            reader.close()
        if not loop or (max_loops is not None and n_loop + 1 >= max_loops):
            break
    time.sleep(0.5)  # reliable writers retransmit what a subscriber still lacks
    return published


def _wait_for_subscribers(writers: dict[str, RawWriter], wait_s: float) -> None:
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if all(w.subscribers() > 0 for w in writers.values()):
            return
        time.sleep(0.05)
    if lonely := [t for t, w in writers.items() if w.subscribers() == 0]:
        log.info("no subscriber after %.1f s on %s; publishing anyway", wait_s, ", ".join(sorted(lonely)))
