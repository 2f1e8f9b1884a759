# GPU override: the learner and the discriminator each reserve one NVIDIA GPU (their device
# is `auto` by default, TEAMHOI_DEVICE, so they use CUDA when the container sees one).
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build --scale ray-worker=2 \
#       --exit-code-from launcher
# Needs the NVIDIA Container Toolkit on the host.

x-gpu: &gpu
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  learner:
    <<: *gpu
  discriminator:
    <<: *gpu
  learner-replica:  # each follower replica of a learner group updates on its own GPU too
    <<: *gpu
  discriminator-replica:
    <<: *gpu
