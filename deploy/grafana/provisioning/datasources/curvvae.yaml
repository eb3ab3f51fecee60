# Grafana provisioning: the Prometheus that scrapes the CurvVAE services.
# Copy to /etc/grafana/provisioning/datasources/; the dashboard refers to it by its uid.
apiVersion: 1
datasources:
  - name: CurvVAE Prometheus
    uid: curvvae-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    jsonData:
      timeInterval: 5s      # = scrape_interval in deploy/prometheus/prometheus.yml
