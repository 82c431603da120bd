"""Every message of the contract written to a real MCAP file and read back with mcap's protobuf support."""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from mcap_protobuf.writer import Writer

from foxglove.CompressedImage_pb2 import CompressedImage
from tests.wire.samples import all_messages


def test_every_message_round_trips_through_mcap(tmp_path: Path) -> None:
    messages = all_messages()
    path = tmp_path / "roundtrip.mcap"
    with open(path, "wb") as f, Writer(f) as writer:
        for i, (name, message) in enumerate(messages.items()):
            writer.write_message(f"/{name}", message, log_time=1000 + i, publish_time=1000 + i)
        frame = messages["StereoFrame"]
        image = CompressedImage(data=frame.left.jpeg, format="jpeg", frame_id=frame.left.frame_id)
        image.timestamp.FromNanoseconds(frame.header.capture_wall_ns)
        writer.write_message("/stereo/left/compressed", image, log_time=2000, publish_time=2000)

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = {
            channel.topic: (schema.name, proto)
            for schema, channel, _, proto in reader.iter_decoded_messages()
        }

    assert len(decoded) == len(messages) + 1
    for name, message in messages.items():
        schema_name, proto = decoded[f"/{name}"]
        assert schema_name == message.DESCRIPTOR.full_name
        # Map fields have no wire order: compare deterministic encodings (keys sorted).
        assert proto.SerializeToString(deterministic=True) == message.SerializeToString(deterministic=True), (
            name
        )
    schema_name, image_back = decoded["/stereo/left/compressed"]
    assert schema_name == "foxglove.CompressedImage"
    assert image_back.data == messages["StereoFrame"].left.jpeg
    assert image_back.timestamp.ToNanoseconds() == messages["StereoFrame"].header.capture_wall_ns
