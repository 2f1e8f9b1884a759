# syntax=docker/dockerfile:1
# One image for every TeamHOI role (learner, discriminator, Ray head/workers, launcher); the
# role is the compose service's command. Two stages: the build stage makes /opt/venv from
# wheels; the final image copies the venv (not the wheelhouse), then the code.
#
# Build it with `bash deploy/images.sh` (README "Cluster"): the Python packages come from
# deploy/wheels, a wheelhouse that script fills on the host from deploy/requirements.lock
# (the same wheels as scripts/setup.sh, CPU torch), and PIP_NO_INDEX=1 keeps every pip call
# of the build off the network. PYTHON_IMAGE is the base: python:3.11-slim-bookworm, or the
# stand-in images.sh makes from Debian's own python3 where no registry can be reached.
# Without the script (`docker compose build` with an empty deploy/wheels) pip uses the
# index: torch==2.13.0 then resolves to PyPI's CUDA build (~7 GB image; for a GPU host,
# docker-compose.gpu.yml).
#
# Layers: the dependencies come from the lock and the wheelhouse alone, before any code is
# copied, so an edit of the code rebuilds only the last layers and never reinstalls torch
# or Ray.
ARG PYTHON_IMAGE=python:3.11-slim-bookworm
FROM ${PYTHON_IMAGE} AS build
ARG PIP_NO_INDEX=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INDEX=${PIP_NO_INDEX} \
    PIP_FIND_LINKS=/wheels PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv
WORKDIR /opt/teamhoi
COPY deploy/requirements.lock deploy/requirements.lock
COPY deploy/wheels /wheels
# --only-binary: every pin has a wheel (no compiler in the image)
RUN pip install -q --only-binary=:all: -r deploy/requirements.lock

FROM ${PYTHON_IMAGE}
# OSMesa for offscreen MuJoCo rendering (eval videos), ffmpeg for MP4, redis-tools for
# checks against the compose Redis.
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libosmesa6 libgl1 libegl1 ffmpeg redis-tools \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 1000 --create-home --shell /usr/sbin/nologin teamhoi
# HOME=/tmp: compose runs the container as the launching user (TEAMHOI_UID), who may have no
# home in the image; Ray, torch and matplotlib only need a writable one.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=osmesa \
    HOME=/tmp
COPY --from=build /opt/venv /opt/venv
WORKDIR /opt/teamhoi
COPY assets ./assets
# The code last: a code change rebuilds from here (seconds), the venv layer above stays.
# --no-deps --no-build-isolation: nothing fetched (setuptools is in the lock, so in the venv).
COPY pyproject.toml README.md ./
COPY proto ./proto
COPY services ./services
COPY teamhoi ./teamhoi
RUN pip install -q --no-cache-dir --no-deps --no-build-isolation -e . && python -m services.wire.build_proto
USER 1000:1000
EXPOSE 50051 50052 9101 9102
CMD ["teamhoi", "--help"]
