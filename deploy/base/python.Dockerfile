# Stand-in for python:3.11-slim-bookworm where no registry is reachable (deploy/images.sh):
# Debian 12's own CPython 3.11 (python3-venv brings ensurepip) on the debootstrapped base.
FROM teamhoi-base/debian:bookworm
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && ln -s python3 /usr/bin/python
ENV LANG=C.UTF-8
CMD ["python3"]
