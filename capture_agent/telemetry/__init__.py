"""Game telemetry into the agent: a UDP listener, capture replay, and the decoding pipeline."""
