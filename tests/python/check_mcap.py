"""Independent check of a PrefView session recording with the PyPI mcap readers.

Usage: check_mcap.py SESSION.mcap EXPECTED_DIR

EXPECTED_DIR holds vp<ID>.rgb (and vp<ID>.roi where a mask exists): the raw
bytes the learner cached for each viewpoint. Every message of every channel
must decode (ROS 2 messages with mcap-ros2-support from their ros2msg
schemas, the session's records as JSON), and every recorded image must equal
its cached bytes byte for byte. Prints a JSON summary; exits 1 on any mismatch.
"""

import json
import os
import struct
import sys
from collections import Counter

from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory


class JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


def main(path, expected_dir):
    errors = []
    counts = Counter()
    images, masks, actions = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Ros2DecoderFactory(), JsonDecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            errors.append(f"profile {header.profile!r}, expected 'ros2'")
        summary = reader.get_summary()
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            if ch.message_encoding == "cdr" and (sc is None or sc.encoding != "ros2msg"):
                errors.append(f"{ch.topic}: cdr channel without a ros2msg schema")
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            topic = channel.topic
            counts[topic] += 1
            if schema.name == "sensor_msgs/msg/Image":
                want = "rgb8" if topic.endswith("image_raw") else "mono8"
                if decoded.encoding != want:
                    errors.append(f"{topic}: encoding {decoded.encoding}")
                if len(decoded.data) != decoded.step * decoded.height:
                    errors.append(f"{topic}: {len(decoded.data)} bytes for step*height")
                if decoded.header.frame_id != "camera_color_optical_frame":
                    errors.append(f"{topic}: frame {decoded.header.frame_id}")
                (images if want == "rgb8" else masks)[message.sequence] = bytes(decoded.data)
            elif schema.name == "sensor_msgs/msg/CameraInfo":
                if not (decoded.k[0] > 0 and decoded.k[8] == 1.0 and len(decoded.p) == 12):
                    errors.append(f"{topic}: implausible K {list(decoded.k)}")
            elif schema.name == "tf2_msgs/msg/TFMessage":
                t = decoded.transforms[0]
                q = t.transform.rotation
                norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w) ** 0.5
                if (t.header.frame_id, t.child_frame_id) != ("base_link", "camera_color_optical_frame"):
                    errors.append(f"{topic}: frames {t.header.frame_id} -> {t.child_frame_id}")
                if abs(norm - 1.0) > 1e-6:
                    errors.append(f"{topic}: quaternion norm {norm}")
            elif schema.name == "sensor_msgs/msg/JointState":
                if len(decoded.name) != 6 or len(decoded.position) != 6:
                    errors.append(f"{topic}: {len(decoded.name)} names, {len(decoded.position)} positions")
            elif schema.name == "visualization_msgs/msg/MarkerArray":
                for m in decoded.markers:
                    if m.header.frame_id != "base_link":
                        errors.append(f"{topic}: marker {m.ns}/{m.id} in frame {m.header.frame_id}")
                    if m.type == 5 and len(m.points) % 2:
                        errors.append(f"{topic}: line list {m.ns}/{m.id} with {len(m.points)} points")
                    if m.ns in ("candidates", "evaluation") and len(m.points) != 16:
                        errors.append(f"{topic}: frustum {m.ns}/{m.id} with {len(m.points)} points")
                    counts[f"{topic}#{m.ns}"] += 1
            elif schema.name == "visualization_msgs/msg/ImageMarker":
                if decoded.header.frame_id != "camera_color_optical_frame":
                    errors.append(f"{topic}: frame {decoded.header.frame_id}")
                if not all(0 <= p.x < 4096 and 0 <= p.y < 4096 for p in decoded.points):
                    errors.append(f"{topic}: a point outside the image")
                counts[f"{topic}#points"] += len(decoded.points)
            elif schema.name == "sensor_msgs/msg/PointCloud2":
                names = [f.name for f in decoded.fields]
                if names != ["x", "y", "z", "rgb"] or decoded.point_step != 16:
                    errors.append(f"{topic}: fields {names}, point step {decoded.point_step}")
                if len(decoded.data) != decoded.row_step * decoded.height:
                    errors.append(f"{topic}: {len(decoded.data)} bytes for row_step*height")
                for i in range(decoded.width * decoded.height):
                    x, y, z = struct.unpack_from("<fff", decoded.data, i * 16)
                    if not (abs(x) < 3 and abs(y) < 3 and -1 < z < 3):
                        errors.append(f"{topic}: point {i} at {(x, y, z)} is outside the cell")
                        break
                counts[f"{topic}#points"] += decoded.width * decoded.height
            elif topic == "/prefview/action":
                actions[decoded["index"]] = decoded["meta"]["viewpoint_id"]
    compared = 0
    for seq, data in images.items():
        vp = actions.get(seq)
        if vp is None:
            errors.append(f"image {seq} has no /prefview/action record")
            continue
        for kind, blob in (("rgb", data), ("roi", masks.get(seq))):
            p = os.path.join(expected_dir, f"vp{vp}.{kind}")
            if blob is None or not os.path.exists(p):
                continue
            with open(p, "rb") as e:
                if e.read() != blob:
                    errors.append(f"viewpoint {vp}: recorded {kind} differs from the cached bytes")
            compared += 1
    print(json.dumps({"counts": counts, "images_compared": compared, "errors": errors}))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
