"""The capture agent: runs next to the game (or the simulator), grabs the driver's view, receives
the UDP telemetry, stamps both with one monotonic clock, publishes them on Zenoh, records
sessions to MCAP and applies the joystick commands that come back.

It never imports torch (tests check it in a fresh interpreter). Heavy optional dependencies
(mss, dxcam, pyvjoy, vgamepad, evdev, zenoh, cv2) are imported where they are used.
"""
