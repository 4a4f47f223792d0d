"""The amdrive daemon side: buses, frame logs, state estimation, control loop, safety gate,
telemetry, the simulated vehicle and the benches. Only this package does I/O at run time."""
