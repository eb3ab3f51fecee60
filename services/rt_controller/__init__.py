"""rt_controller: the paper's 500 Hz control computer (interpolation + PID + gravity feed-forward, safety).

One file per concern; only `adapter` and `main` import zenoh:

- `config`        settings (RtControllerSettings)
- `interpolation` the paper's reference: linear from the measured angles to the next waypoint
- `pid`           per-joint PID (D on measurement, clamping anti-windup, bumpless re-basing), scaled by M(q)
- `dynamics`      g(q) and M(q) from Pinocchio
- `safety`        trajectory and measured-state limit checks, errors naming waypoint/joint/value/limit
- `core`          the state machine (IDLE, TRACKING, HOLD, FAULT; one way into holding; safe hold)
- `inputs`        trajectory intake, the single-slot mailbox, reject labels and rate limiting
- `kernel`        the tick's arithmetic in C (`_tick.c`, built at install time) and the one block of memory it owns
- `loop`          one tick from payload bytes to effort bytes, realtime or lockstep clock
- `timing`        absolute-deadline timer (sleep then spin, overruns) and tick statistics
- `metrics`       Prometheus metrics
- `adapter`       Zenoh subscribers/publishers, the loop thread, housekeeping
- `main`          curvvae-rt-controller
"""
