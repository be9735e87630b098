"""Synthetic IMU: physically consistent scenarios, fault injection and a pty serial device.

- ``scenarios.generate(name, ...)`` -> ``SimResult`` (samples + ground truth), see docs/scenarios.md;
- ``stream.build_stream(sim, faults)`` -> the exact bytes the device sends (wire format v1);
- ``device.SyntheticDevice`` streams them in real time on a pty with a stable symlink path;
- ``faults`` holds the fault model (garbage, bit flips, drops, a disconnect).

Uses only acquire's encoder (``acquire.wire``), so the simulator and the decoder share one wire format.
"""
