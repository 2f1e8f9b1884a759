# Stand-in for redis:7 (deploy/images.sh): Debian 12's redis-server 7.0 and redis-cli (the
# compose health check). compose gives the command line and the user.
FROM teamhoi-base/debian:bookworm
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends redis-server \
 && rm -rf /var/lib/apt/lists/*
EXPOSE 6379
CMD ["redis-server"]
