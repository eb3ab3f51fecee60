# Grafana provisioning: load the CurvVAE dashboard from files.
# Copy to /etc/grafana/provisioning/dashboards/ and deploy/grafana/dashboards/curvvae.json to
# the path below.
apiVersion: 1
providers:
  - name: curvvae
    folder: CurvVAE
    type: file
    disableDeletion: true
    allowUiUpdates: true
    options:
      path: /var/lib/grafana/dashboards/curvvae
