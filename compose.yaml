# The CPU pipeline as a one-shot container. The full deployment (redis, api, cpu/gpu workers,
# vlm server, dashboard) replaces this with the service issue.
services:
  prose:
    build:
      context: .
      dockerfile: docker/Dockerfile.cpu
    command: ["demo"]
    volumes:
      - ./data:/data
