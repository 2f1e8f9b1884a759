# syntax=docker/dockerfile:1
# One image for every TeamHOI role (learner, discriminator, Ray head/workers, launcher); the
# role is the compose service's command. Two stages: the build stage has the compilers and
# makes /opt/venv; the final image copies the venv and the code, and has no compiler.
#
# Layers: the dependencies come from deploy/requirements.lock alone (the same pins as
# scripts/setup.sh), before any code is copied, so an edit of the code rebuilds only the
# last layers and never reinstalls torch or Ray. torch==2.13.0 resolves to PyPI's CUDA
# build here: the learner and discriminator (device auto) use a GPU when compose passes
# one through (docker-compose.gpu.yml).

FROM python:3.11-slim-bookworm AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
# Compilers for any wheel-less pin; Debian's security updates should flow, so no version pins.
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends gcc g++ \
 && rm -rf /var/lib/apt/lists/* \
 && python -m venv /opt/venv
WORKDIR /opt/teamhoi
COPY deploy/requirements.lock deploy/requirements.lock
RUN pip install -q -r deploy/requirements.lock
COPY pyproject.toml README.md ./
COPY proto ./proto
COPY services ./services
COPY teamhoi ./teamhoi
RUN pip install -q --no-deps -e . && python -m services.wire.build_proto

FROM python:3.11-slim-bookworm
# OSMesa for offscreen MuJoCo rendering (eval videos), ffmpeg for MP4, redis-tools for
# checks against the compose Redis.
# hadolint ignore=DL3008
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends libosmesa6 libgl1 libegl1 ffmpeg redis-tools \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 1000 --create-home --shell /usr/sbin/nologin teamhoi
# HOME=/tmp: compose runs the container as the launching user (TEAMHOI_UID), who may have no
# home in the image; Ray, torch and matplotlib only need a writable one.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=osmesa \
    HOME=/tmp
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/teamhoi /opt/teamhoi
COPY assets /opt/teamhoi/assets
WORKDIR /opt/teamhoi
USER 1000:1000
EXPOSE 50051 50052 9101 9102
CMD ["teamhoi", "--help"]
