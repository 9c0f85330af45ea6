"""The shared language between DeepRacing roles: messages, keys, codecs, F1 formats, Bézier math.

Nothing here imports torch, zenoh or another role; roles import this package, never each other.
"""

PROTOCOL_VERSION = "v1"
