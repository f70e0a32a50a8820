"""The N-module closed loop: any number of active modules, per-neighbour tracks, shared
estimates over the telemetry link, contact events (docs/multi-module.md)."""
