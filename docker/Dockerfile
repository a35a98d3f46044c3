# PROSE images, one file, two targets (shared layers):
#   cpu  the API (`prose serve`), the cpu / vlm stage workers and the weight-free backends; PyAV
#        (FFmpeg in its wheel) decodes video uploads.
#   gpu  the gpu stage worker: the same plus torch, the `gpu` extra (transformers, ...) and the
#        geometry model packages (Depth Anything 3 from PyPI; VGGT, VGGT-Omega, MapAnything from git).
#
#   docker build -f docker/Dockerfile --target cpu -t prose-cpu .
#   docker build -f docker/Dockerfile --target gpu -t prose-gpu .
#
# Build arguments:
#   BASE_IMAGE  any Debian bookworm image (python3 3.11 from apt); `make deploy-test` passes a
#               local debootstrap image, since its machine reaches no registry.
#   PIP_OPTS    extra pip options for every install, e.g. `--no-index --find-links /wheels` with a
#               wheelhouse mounted at build time (podman build -v WHEELS:/wheels:ro).
#   TORCH_SPEC  the torch build of the gpu target. transformers 5 refuses torch < 2.6; the default
#               PyPI wheels bundle the CUDA runtime (the host needs the NVIDIA driver and
#               container toolkit only).
#   CPU_SMOKE   1: SMOKE_TORCH_SPEC in place of TORCH_SPEC, without triton, and no git-only model
#               packages, so the gpu target builds and runs its worker on a machine without a GPU
#               (make deploy-test: tiny random DA3 / SAM 3 networks on the CPU).
#   SMOKE_TORCH_SPEC  the torch + torchvision of CPU_SMOKE=1: a pair that imports together and runs
#               on the CPU (SAM 3's processor needs torchvision; PyPI's torchvision does not load
#               beside a CPU-only torch build). Default: the CUDA build 2.14.1 / 0.29.1.
#   VGGT_REF, VGGT_OMEGA_REF, MAPANYTHING_REF  git refs of the model packages; pin commits.
ARG BASE_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS base
# libusb / libgomp / libegl1 / libgl1: open3d (its module links EGL and GL even headless);
# ca-certificates: HTTPS from the workers (VLM, webhooks); redis-server: `prose serve` without
# PROSE_REDIS_URL embeds one, and a machine without an image registry runs compose's redis
# service from this image (PROSE_REDIS_IMAGE; make deploy-test).
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv libusb-1.0-0 libgomp1 libegl1 libgl1 \
      ca-certificates redis-server \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
 && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONUNBUFFERED=1
WORKDIR /app

# The requirement lists, read from pyproject.toml. The stages below copy the lists, not
# pyproject.toml: a change to it that leaves a list as it was (tool settings, package data, version)
# keeps that list's install layers cached.
FROM base AS requirements
COPY pyproject.toml ./
COPY docker/requirements.py ./docker/
RUN mkdir /requirements \
 && python docker/requirements.py runtime > /requirements/runtime.txt \
 && python docker/requirements.py gpu --without torch,torchvision > /requirements/gpu.txt \
 && python docker/requirements.py da3 >> /requirements/gpu.txt

# The runtime dependencies before the source: a code change does not reinstall them.
FROM base AS deps
ARG PIP_OPTS=""
COPY --from=requirements /requirements/runtime.txt /requirements/
RUN pip install ${PIP_OPTS} -r /requirements/runtime.txt

FROM deps AS cpu
ARG PIP_OPTS=""
COPY pyproject.toml README.md ./
COPY prose ./prose
COPY jobs ./jobs
COPY service ./service
COPY workers ./workers
RUN pip install ${PIP_OPTS} --no-deps . \
 && rm -rf build *.egg-info \
 && python -c "import av, open3d, prose.cli, service.app, workers.pool, prose.eval.fake_openai"
ENTRYPOINT ["prose"]
CMD ["--help"]

FROM deps AS gpu-deps
ARG PIP_OPTS=""
ARG CPU_SMOKE=0
ARG TORCH_SPEC="torch==2.13.0 torchvision==0.28.0"
ARG SMOKE_TORCH_SPEC="torch==2.14.1 torchvision==0.29.1"
ARG DA3_VERSION=0.1.1
ARG VGGT_REF=main
ARG VGGT_OMEGA_REF=main
ARG MAPANYTHING_REF=main
COPY --from=requirements /requirements/gpu.txt /requirements/
# torch first, pinned, so that the extra's `torch>=...` finds it satisfied and pip swaps nothing.
# Depth Anything 3 without its declared dependencies (xformers, pycolmap, moviepy, ...: its
# training and export tools); the network needs only what the `da3` extra lists.
# CPU_SMOKE=1 removes triton at the end (torch.compile's GPU kernel compiler, 0.9 GB, unused on the
# CPU): pip resolves torch's own dependencies at every install, so it cannot be left out before.
RUN set -eu; \
    torch_spec="$TORCH_SPEC"; [ "$CPU_SMOKE" != 1 ] || torch_spec="$SMOKE_TORCH_SPEC"; \
    pip install ${PIP_OPTS} $torch_spec; \
    pip install ${PIP_OPTS} -r /requirements/gpu.txt; \
    pip install ${PIP_OPTS} --no-deps "depth-anything-3==${DA3_VERSION}"; \
    if [ "$CPU_SMOKE" != 1 ]; then \
      apt-get update && apt-get install -y --no-install-recommends git libgl1 libglib2.0-0; \
      rm -rf /var/lib/apt/lists/*; \
      pip install ${PIP_OPTS} \
        "git+https://github.com/facebookresearch/vggt@${VGGT_REF}" \
        "git+https://github.com/facebookresearch/vggt-omega@${VGGT_OMEGA_REF}" \
        "git+https://github.com/facebookresearch/map-anything@${MAPANYTHING_REF}"; \
      python -c "import vggt, vggt_omega, mapanything"; \
    else \
      pip uninstall -y -q triton; \
    fi; \
    python -c "import torch, torchvision, transformers, depth_anything_3.cfg; print('torch', torch.__version__, 'torchvision', torchvision.__version__, 'transformers', transformers.__version__)"

FROM gpu-deps AS gpu
ARG PIP_OPTS=""
COPY pyproject.toml README.md ./
COPY prose ./prose
COPY jobs ./jobs
COPY service ./service
COPY workers ./workers
RUN pip install ${PIP_OPTS} --no-deps . \
 && rm -rf build *.egg-info \
 && python -c "import prose.cli, service.app, workers.pool, prose.models.da3, prose.eval.tiny_models"
# Checkpoints live in the hub cache on the /models volume (compose: `prose-models`). Offline by
# default: a worker refuses at start, naming the setting, any weights missing from that cache.
ENV HF_HOME=/models/huggingface \
    HF_HUB_OFFLINE=1 \
    TORCH_HOME=/models/torch \
    PYTORCH_CUDA_ALLOC_CONF=expandable_segments:True
VOLUME /models
ENTRYPOINT ["prose"]
CMD ["--help"]
