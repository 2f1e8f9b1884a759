# Stand-in for prom/prometheus (deploy/images.sh): Debian 12's prometheus 2.42. Like the
# upstream image it runs as nobody with its data in /prometheus; /bin/prometheus (compose's
# entrypoint) exists through the merged /usr.
FROM teamhoi-base/debian:bookworm
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /prometheus /etc/prometheus && chown 65534:65534 /prometheus
USER 65534:65534
EXPOSE 9090
VOLUME ["/prometheus"]
ENTRYPOINT ["/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
