# One image for every TeamHOI role (learner, discriminator, Ray head/workers, launcher).
# Built by `docker compose build`; the role is chosen by the compose service's command.
FROM python:3.11-slim-bookworm

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    MUJOCO_GL=osmesa \
    PIP_NO_CACHE_DIR=1

# OSMesa for offscreen MuJoCo rendering (eval videos), ffmpeg for MP4, redis-tools for
# health checks against the compose Redis.
RUN apt-get update -qq \
 && apt-get install -y -qq --no-install-recommends libosmesa6 libgl1 libegl1 ffmpeg redis-tools gcc g++ \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/teamhoi
COPY pyproject.toml README.md ./
COPY teamhoi ./teamhoi
COPY services ./services
COPY proto ./proto
COPY assets ./assets
# torch==2.13.0 is pinned in pyproject.toml; inside the image pip takes the PyPI build (CUDA
# capable), so the learner uses a GPU when the host passes one through.
RUN pip install -q --upgrade pip && pip install -q -e . && python -m services.common.build_proto

EXPOSE 50051 50052 9101 9102
CMD ["teamhoi", "--help"]
