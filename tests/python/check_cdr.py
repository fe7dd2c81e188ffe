"""Independent check of PrefView's ROS 2 wire messages with mcap-ros2-support's
CDR codec, driven only by the interface definitions' text.

Usage: check_cdr.py MANIFEST.json

MANIFEST is a list of {name, definition, cdr_hex, value}: `definition` is the
ros2msg text (the message, then its dependencies), `cdr_hex` what PrefView
put on the wire, `value` the same message as JSON. Each message must decode to
`value`, and encoding `value` must give back `cdr_hex` byte for byte. Prints a
JSON summary; exits 1 on any mismatch.
"""

import json
import sys

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic


def plain(v):
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if hasattr(v, "__slots__"):
        return {k: plain(getattr(v, k)) for k in v.__slots__}
    return v


def main(path):
    manifest = json.load(open(path))
    errors = []
    for m in manifest:
        name, text = m["name"], m["definition"]
        data = bytes.fromhex(m["cdr_hex"])
        try:
            decoded = plain(generate_dynamic(name, text)[name](data))
        except Exception as e:  # noqa: BLE001 - report every failure, not the first
            errors.append(f"{name}: does not decode: {e!r}")
            continue
        if decoded != m["value"]:
            errors.append(f"{name}: decodes to {decoded} not {m['value']}")
        encoded = serialize_dynamic(name, text)[name](m["value"])
        if bytes(encoded) != data:
            errors.append(
                f"{name}: encoding the value gives {bytes(encoded).hex()} not {data.hex()}"
            )
    print(json.dumps({"messages": len(manifest), "errors": errors}))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
