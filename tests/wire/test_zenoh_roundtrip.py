"""Every message of the contract through a real `m2r router` between two client sessions on loopback."""

from __future__ import annotations

import threading

import zenoh

from services.common import wire
from services.common.config import ZenohSettings
from services.common.keys import FleetKeys
from services.common.session import demo_publisher, open_session
from tests.conftest import wait_until
from tests.wire.samples import all_messages


def test_every_message_round_trips_through_the_router(router) -> None:
    settings = ZenohSettings(connect=[router.endpoint])
    keys = FleetKeys("test")
    messages = all_messages()
    received: dict[str, tuple[bytes, str]] = {}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with lock:
            received[name] = (sample.payload.to_bytes(), str(sample.encoding))

    with open_session(settings) as subscriber_session, open_session(settings) as publisher_session:
        # Callback subscriber: samples are handled on Zenoh's thread as they arrive, nothing buffered.
        subscriber = subscriber_session.declare_subscriber(f"{keys.prefix}/roundtrip/*", on_sample)
        publishers = {
            name: demo_publisher(publisher_session, f"{keys.prefix}/roundtrip/{name}", wire.schema_name(m))
            for name, m in messages.items()
        }
        # The publisher learns of the subscriber through the router; retry until the first one lands.
        assert wait_until(lambda: publishers["Ack"].put(b"") or "Ack" in received, timeout_s=10)
        with lock:
            received.clear()
        for name, message in messages.items():
            publishers[name].put(wire.encode(message))
        assert wait_until(lambda: len(received) == len(messages), timeout_s=10), sorted(received)
        subscriber.undeclare()

    for name, message in messages.items():
        payload, encoding = received[name]
        assert payload == wire.encode(message), name
        assert encoding.endswith(wire.schema_name(message)), encoding
        decoded = wire.decode(type(message), payload)
        assert decoded == message
        if decoded.DESCRIPTOR.fields_by_name.get("header") is not None:
            assert decoded.header.station == "station-1"
            assert decoded.header.seq == message.header.seq
            assert decoded.header.capture_mono_ns == 123_456_789_012
            assert decoded.header.capture_wall_ns == message.header.capture_wall_ns
