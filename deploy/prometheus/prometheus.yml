# Prometheus for a CurvVAE lab machine: every service's /metrics and the alert rules.
#
# Stand-alone:  prometheus --config.file=/etc/curvvae/prometheus/prometheus.yml
# Existing server: copy the scrape_configs below and the rule file into yours.
#
# Ports are the ones in /etc/curvvae/<service>.toml (metrics_port); the services bind
# their metrics to 127.0.0.1 by default, so this server runs on the same host. For a
# service on another host (the model server on a GPU box), set its metrics_host to an
# address this server can reach and change the target (docs/deployment.md, "Scale out").

global:
  scrape_interval: 5s        # the loop metrics are histograms: 5 s keeps rates fresh and cheap
  scrape_timeout: 4s
  evaluation_interval: 5s

rule_files:
  - curvvae-alerts.yml

scrape_configs:
  - job_name: curvvae-router
    static_configs:
      - targets: ["127.0.0.1:9460"]
        labels: {service: router, host: rt-pc}
  - job_name: curvvae-model-server
    static_configs:
      - targets: ["127.0.0.1:9461"]
        labels: {service: model_server, host: rt-pc}
  - job_name: curvvae-sim-robot
    static_configs:
      - targets: ["127.0.0.1:9462"]
        labels: {service: sim_robot, host: rt-pc}
  - job_name: curvvae-rt-controller
    static_configs:
      - targets: ["127.0.0.1:9463"]
        labels: {service: rt_controller, host: rt-pc}
  - job_name: curvvae-planner
    static_configs:
      - targets: ["127.0.0.1:9464"]
        labels: {service: planner, host: rt-pc}
  - job_name: curvvae-console
    static_configs:
      - targets: ["127.0.0.1:9465"]
        labels: {service: console, host: rt-pc}
  - job_name: curvvae-recorder
    static_configs:
      - targets: ["127.0.0.1:9466"]
        labels: {service: recorder, host: rt-pc}
