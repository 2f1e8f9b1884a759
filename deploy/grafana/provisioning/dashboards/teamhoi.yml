apiVersion: 1
providers:
  - name: teamhoi
    folder: TeamHOI
    type: file
    disableDeletion: false
    options:
      path: /var/lib/grafana/dashboards
