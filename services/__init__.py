"""The robot-side processes of CurvVAE, one package per service (see services/README.md).

`services.runtime` is the shared service runtime every process is built on: layered
settings, the one Zenoh session helper, the service lifecycle (signals, liveliness,
systemd notify), events and Prometheus metrics. `services.router` is the optional
Zenoh router for multi-host deployments.
"""
