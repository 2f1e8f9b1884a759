# Scrapes the TeamHOI services of the compose cluster (docker-compose.yml).
# The learner and discriminator have fixed ports (9101 / 9102, ServiceSettings cluster
# defaults); the rollout actors of each Ray worker (node) are served summed by one of them
# on a free port (services/wire/node_metrics.py: one target per node, whatever its actor
# count), so the launcher keeps those endpoints in <run>/prometheus_targets.json (file_sd
# format, rewritten as nodes' endpoints come, go and move), which this container reads from
# the shared runs volume. Prometheus globs only the last path element of a file_sd path, so
# the compose run folder is named.
# Checked by `promtool check config` (tests/unit/test_deploy_tools.py).
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: teamhoi-learner
    static_configs:
      - targets: ["learner:9101"]
        labels: {run: cluster}  # the compose run folder (/runs/cluster), as file_sd labels actors
  - job_name: teamhoi-discriminator
    static_configs:
      - targets: ["discriminator:9102"]
        labels: {run: cluster}
  - job_name: teamhoi-actors
    file_sd_configs:
      - files: ["/runs/cluster/prometheus_targets.json"]
        refresh_interval: 10s
    relabel_configs:
      # prometheus_targets.json also lists the two services; keep only the actors' nodes here.
      - source_labels: [job]
        regex: teamhoi-actor
        action: keep
