# The control node's pulse on <namespace>/heartbeat (best effort, every
# ros2.heartbeat_ms). A learner that hears none for ros2.peer_timeout_ms
# reports the control node gone.
builtin_interfaces/Time stamp
# Fully qualified node name.
string node
# Random per start: a change means the control node restarted.
uint64 instance_id
uint32 period_ms
# Client and request ids of the request received last (a learner resends a
# request this does not acknowledge).
uint64 last_client_id
uint64 last_request_id
uint64 requests_received
# One HMAC-SHA256 tag (32 bytes) per key of the control node, of instance_id
# and a SHA-256 of every field above; empty without a key. A learner with a
# key hears only heartbeats one of whose tags verifies under its key.
uint8[] auth
