# PROSE service: redis, API, stage workers (cpu / gpu / vlm queues), a VLM server, an RQ dashboard.
# Works with `docker compose` and with `podman-compose` (make deploy-test brings it up with podman).
#
#   docker compose --profile gpu up -d       # GPU host: the gpu worker and vLLM (docker/README.md)
#   docker compose --profile cpu up -d       # no GPU: one worker serves the gpu queue with the CPU backends
#   ... --profile dashboard                  # add the RQ dashboard (127.0.0.1:9181)
#   ... --profile fake-vlm                   # a fake OpenAI-compatible VLM (tests; set PROSE_VLM_BASE_URL)
# Without a profile: redis, api, cpu and vlm workers only.
#
# Variables: README.md ("Service") and docker/README.md; put them in a .env file next to this one.
# Ports are published on loopback unless PROSE_API_BIND says otherwise.

x-prose-env: &prose-env
  PROSE_REDIS_URL: redis://redis:6379/0
  PROSE_STORE_DIR: /store
  PROSE_API_KEYS: ${PROSE_API_KEYS:?set PROSE_API_KEYS to the SHA-256 hex digests of the API keys}
  PROSE_WEBHOOK_SECRET: ${PROSE_WEBHOOK_SECRET:-}
  PROSE_MAX_UPLOAD_BYTES: ${PROSE_MAX_UPLOAD_BYTES:-2147483648}
  PROSE_STAGE_RETRIES: ${PROSE_STAGE_RETRIES:-2}
  PROSE_VLM_API_KEY: ${PROSE_VLM_API_KEY:-}
  # Merged under every submission's options (the API stores them with the job, so the workers use
  # them): the VLM server, the model it serves, its image limit, and non-thinking mode
  # (disable_thinking: the client sends chat_template_kwargs only when it is set; vLLM's Qwen3
  # templates read it, hosted APIs reject it).
  PROSE_DEFAULT_OPTIONS: '{"vlm": {"base_url": "${PROSE_VLM_BASE_URL:-http://vlm:8000/v1}", "model": "${PROSE_VLM_MODEL:-Qwen/Qwen3-VL-8B-Instruct}", "max_images_per_request": ${PROSE_VLM_MAX_IMAGES:-8}, "disable_thinking": true}}'

# The CPU image (docker/Dockerfile, target cpu): API, cpu / vlm workers, the fake VLM.
x-cpu-image: &cpu-image
  image: ${PROSE_CPU_IMAGE:-prose-cpu:latest}
  build:
    context: .
    dockerfile: docker/Dockerfile
    target: cpu
    args: {BASE_IMAGE: "${PROSE_BASE_IMAGE:-debian:bookworm-slim}"}

# A stage worker is healthy when Redis answers and a worker of its container is registered.
x-worker-health: &worker-health
  test: ["CMD", "python", "-m", "workers.health"]
  interval: 10s
  timeout: 5s
  retries: 6
  start_period: 60s

services:
  redis:
    # Any image with redis-server on its PATH: the official one, or the CPU image where no registry
    # is reachable (make deploy-test).
    image: ${PROSE_REDIS_IMAGE:-redis:7-alpine}
    # AOF on the redis-data volume: queued and running jobs survive a Redis restart. Protected
    # mode off: it would refuse the other containers (Redis is on the compose network only).
    entrypoint: ["redis-server"]
    command: ["--dir", "/data", "--appendonly", "yes", "--maxmemory-policy", "noeviction", "--protected-mode", "no"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *cpu-image
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *prose-env
    ports: ["${PROSE_API_BIND:-127.0.0.1}:${PROSE_API_PORT:-8000}:8000"]
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 30s
    restart: unless-stopped

  worker-cpu:
    <<: *cpu-image
    command: ["worker", "--queues", "cpu"]
    environment: *prose-env
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck: *worker-health
    deploy: {replicas: "${PROSE_CPU_WORKERS:-2}"}
    restart: unless-stopped

  worker-vlm:
    # HTTP-bound stages (listing, correspondence): many in flight, no GPU of its own.
    <<: *cpu-image
    command: ["worker", "--queues", "vlm"]
    environment: *prose-env   # the server's URL reaches the stages through PROSE_DEFAULT_OPTIONS
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck: *worker-health
    deploy: {replicas: "${PROSE_VLM_WORKERS:-2}"}
    restart: unless-stopped

  # --profile cpu: no GPU; one worker runs the gpu queue's stages with the CPU backends.
  worker-gpu-on-cpu:
    <<: *cpu-image
    profiles: ["cpu"]
    command: ["worker", "--queues", "gpu"]
    environment: *prose-env
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck: *worker-health
    restart: unless-stopped

  # --profile gpu: the geometry / segmentation models (docker/Dockerfile, target gpu), pinned to
  # PROSE_WORKER_GPU. Weights come from the prose-models volume (hub cache, offline).
  worker-gpu:
    profiles: ["gpu"]
    image: ${PROSE_GPU_IMAGE:-prose-gpu:latest}
    build:
      context: .
      dockerfile: docker/Dockerfile
      target: gpu
      args: {BASE_IMAGE: "${PROSE_BASE_IMAGE:-debian:bookworm-slim}", CPU_SMOKE: "${PROSE_CPU_SMOKE:-0}"}
    command: ["worker", "--queues", "gpu"]
    environment: *prose-env
    volumes: ["store:/store", "models:/models"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck: *worker-health
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, device_ids: ["${PROSE_WORKER_GPU:-1}"], capabilities: [gpu]}]
    restart: unless-stopped

  vlm:
    # OpenAI-compatible server for the VLM listing / matcher backends, pinned to PROSE_VLM_GPU.
    # One GPU shared with worker-gpu: PROSE_VLM_GPU=PROSE_WORKER_GPU=0 and
    # PROSE_VLM_GPU_MEMORY=0.5 (vLLM otherwise takes 90 % of the card; docker/README.md).
    profiles: ["gpu"]
    image: ${PROSE_VLLM_IMAGE:-vllm/vllm-openai:latest}
    command:
      - "--model=${PROSE_VLM_MODEL:-Qwen/Qwen3-VL-8B-Instruct}"
      - "--max-model-len=${PROSE_VLM_MAX_LEN:-16384}"
      - "--limit-mm-per-prompt={\"image\": ${PROSE_VLM_MAX_IMAGES:-8}}"
      - "--default-chat-template-kwargs={\"enable_thinking\": false}"
      - "--gpu-memory-utilization=${PROSE_VLM_GPU_MEMORY:-0.9}"
      - "--port=8000"
    environment:
      VLLM_API_KEY: ${PROSE_VLM_API_KEY:-}   # empty: no key required (the workers send PROSE_VLM_API_KEY)
      HF_HOME: /models/huggingface           # the same hub cache as worker-gpu
      HF_HUB_OFFLINE: "1"
    volumes: ["models:/models"]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
      interval: 30s
      timeout: 5s
      retries: 20
      start_period: 300s   # model load
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, device_ids: ["${PROSE_VLM_GPU:-0}"], capabilities: [gpu]}]
    restart: unless-stopped

  # --profile fake-vlm: a fake OpenAI-compatible server (prose.eval.fake_openai --plausible) that
  # answers each question of the stages in its shape (an object list, a pair of the listed objects,
  # "the same object" to both verification questions); with PROSE_VLM_BASE_URL=http://fake-vlm:8000/v1
  # the stages use it in place of vLLM (make deploy-test).
  fake-vlm:
    <<: *cpu-image
    profiles: ["fake-vlm"]
    entrypoint: ["python", "-m", "prose.eval.fake_openai", "--host", "0.0.0.0", "--port", "8000", "--plausible"]
    command: []
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/models')"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  dashboard:
    profiles: ["dashboard"]
    image: eoranged/rq-dashboard:latest
    environment: {RQ_DASHBOARD_REDIS_URL: "redis://redis:6379/0"}
    ports: ["127.0.0.1:9181:9181"]
    depends_on: {redis: {condition: service_healthy}}

volumes:
  redis-data: {}
  store: {}
  # The hub cache of worker-gpu and vLLM, under one name (docker/README.md fills it); the deploy
  # test names its own (PROSE_MODELS_VOLUME) so that it never touches a deployment's weights.
  models: {name: "${PROSE_MODELS_VOLUME:-prose-models}"}
