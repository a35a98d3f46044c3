# PROSE service: redis, API, stage workers (cpu / gpu / vlm queues), a VLM server and an RQ dashboard.
#
#   docker compose --profile gpu up        # full deployment (NVIDIA GPUs; docker/Dockerfile.gpu)
#   docker compose --profile cpu up        # no GPU: one worker serves every queue with the CPU backends
# Without a profile: redis, api, cpu and vlm workers and the dashboard only.
#
# Not exercised by `make test` (no Docker engine on the development machines). Variables are
# documented in README.md ("Service"); put them in a .env file next to this one.

x-prose-env: &prose-env
  PROSE_REDIS_URL: redis://redis:6379/0
  PROSE_STORE_DIR: /store
  PROSE_API_KEYS: ${PROSE_API_KEYS:?set PROSE_API_KEYS to the SHA-256 hex digests of the API keys}
  PROSE_WEBHOOK_SECRET: ${PROSE_WEBHOOK_SECRET:-}
  PROSE_MAX_UPLOAD_BYTES: ${PROSE_MAX_UPLOAD_BYTES:-2147483648}
  PROSE_VLM_API_KEY: ${PROSE_VLM_API_KEY:-}
  # Merged under every submission's options (the API stores them with the job, so the workers use
  # them): the compose VLM server, the model it serves, its image limit, and non-thinking mode
  # (disable_thinking: the client sends chat_template_kwargs only when it is set; vLLM's Qwen3
  # templates read it, hosted APIs reject it).
  PROSE_DEFAULT_OPTIONS: '{"vlm": {"base_url": "http://vlm:8000/v1", "model": "${PROSE_VLM_MODEL:-Qwen/Qwen3-VL-8B-Instruct}", "max_images_per_request": ${PROSE_VLM_MAX_IMAGES:-8}, "disable_thinking": true}}'

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: {context: ., dockerfile: docker/Dockerfile.cpu}
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *prose-env
    ports: ["8000:8000"]
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  worker-cpu:
    build: {context: ., dockerfile: docker/Dockerfile.cpu}
    command: ["worker", "--queues", "cpu"]
    environment: *prose-env
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    deploy: {replicas: 2}
    restart: unless-stopped

  worker-gpu:
    profiles: ["gpu"]
    build: {context: ., dockerfile: docker/Dockerfile.gpu}   # written with the model-backend issues
    command: ["worker", "--queues", "gpu"]
    environment: *prose-env
    volumes: ["store:/store", "models:/models"]
    depends_on: {redis: {condition: service_healthy}}
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
    restart: unless-stopped

  worker-vlm:
    # HTTP-bound stages (listing, correspondence): many in flight, no GPU of its own.
    build: {context: ., dockerfile: docker/Dockerfile.cpu}
    command: ["worker", "--queues", "vlm"]
    environment: *prose-env   # the server's URL reaches the stages through PROSE_DEFAULT_OPTIONS
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    deploy: {replicas: 4}
    restart: unless-stopped

  vlm:
    # OpenAI-compatible server for the VLM listing / matcher backends.
    profiles: ["gpu"]
    image: vllm/vllm-openai:latest
    command:
      - "--model=${PROSE_VLM_MODEL:-Qwen/Qwen3-VL-8B-Instruct}"
      - "--max-model-len=${PROSE_VLM_MAX_LEN:-16384}"
      - "--limit-mm-per-prompt={\"image\": ${PROSE_VLM_MAX_IMAGES:-8}}"
      - "--default-chat-template-kwargs={\"enable_thinking\": false}"
      - "--port=8000"
    environment:
      VLLM_API_KEY: ${PROSE_VLM_API_KEY:-}   # empty: no key required (the workers send PROSE_VLM_API_KEY)
    volumes: ["models:/root/.cache/huggingface"]
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health')"]
      interval: 30s
      timeout: 5s
      retries: 20
      start_period: 300s   # model download and load
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]
    restart: unless-stopped

  dashboard:
    image: eoranged/rq-dashboard:latest
    environment: {RQ_DASHBOARD_REDIS_URL: "redis://redis:6379/0"}
    ports: ["127.0.0.1:9181:9181"]
    depends_on: {redis: {condition: service_healthy}}

  # --profile cpu: everything on one machine without a GPU (CPU backends only).
  worker-all-cpu:
    profiles: ["cpu"]
    build: {context: ., dockerfile: docker/Dockerfile.cpu}
    command: ["worker", "--queues", "gpu,vlm,cpu"]
    environment: *prose-env
    volumes: ["store:/store"]
    depends_on: {redis: {condition: service_healthy}}
    restart: unless-stopped

volumes:
  redis-data: {}
  store: {}
  models: {}
