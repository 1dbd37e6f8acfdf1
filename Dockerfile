# Images of the DPC service (the default target) and of the training pipeline. docs/deployment.md explains them.
#
#   docker build -t dpc-service .                        # serves every *.onnx mounted at /models
#   docker build --build-arg MODELS=artifacts -t dpc-service:baked .   # ... or copies artifacts/*.onnx in
#   docker build --target trainer -t dpc-trainer .       # trains one building's policy (torch, CPU)
#
# Both start from Debian's slim image and Debian's python3, so scripts/build-image can build them without a Docker
# engine or a registry, on a stand-in base made with debootstrap. Dependencies are installed in layers before the
# code is copied: editing the code rebuilds only the last layers.

ARG BASE_IMAGE=debian:bookworm-slim

# ---- python: Debian's python3 and nothing else; the base of every stage ----
FROM ${BASE_IMAGE} AS python
ENV LANG=C.UTF-8 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
# Versions come from the pinned Debian release (bookworm); pinning each package would break on every point release.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/*

# ---- requirements: the dependency lists of the extras, so the install layers change only when those do ----
FROM python AS requirements
WORKDIR /src
COPY pyproject.toml deploy/requirements.py ./
RUN python3 requirements.py pyproject.toml service > /requirements-service.txt \
    && python3 requirements.py pyproject.toml training emulator > /requirements-trainer.txt

# ---- venv-builder: python3-venv (ensurepip) is needed to make a venv, not to run one ----
FROM python AS venv-builder
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-venv \
    && rm -rf /var/lib/apt/lists/*

# ---- service-venv: only the .[service] extra (no torch, no training, no emulator) ----
FROM venv-builder AS service-venv
# pip's own settings, for builds behind a TLS-inspecting proxy or from a local wheel mirror (unset by default;
# scripts/build-image passes them through, with the files mounted for the build only, never copied in).
ARG PIP_CERT
ARG PIP_FIND_LINKS
COPY --from=requirements /requirements-service.txt /tmp/requirements.txt
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --disable-pip-version-check -r /tmp/requirements.txt \
    && /opt/venv/bin/pip uninstall --yes --disable-pip-version-check pip setuptools \
    && find /opt/venv/lib -depth -type d -name tests -path '*/site-packages/*' -exec rm -rf {} +

# ---- trainer: the training pipeline (and the emulator, to make data when a building has none) ----
FROM venv-builder AS trainer
# torch's CPU-only wheels; the default wheels on PyPI pull several GB of CUDA libraries.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_CERT
ARG PIP_FIND_LINKS
COPY --from=requirements /requirements-trainer.txt /tmp/requirements.txt
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir --disable-pip-version-check \
        --extra-index-url "${TORCH_INDEX_URL}" -r /tmp/requirements.txt
RUN useradd --system --uid 10001 --user-group --home-dir /tmp --shell /usr/sbin/nologin dpc
WORKDIR /app
COPY service/ service/
COPY training/ training/
COPY emulator/ emulator/
COPY deploy/train-policy /usr/local/bin/train-policy
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    MPLBACKEND=Agg
USER 10001:10001
ENTRYPOINT ["train-policy"]
CMD ["--help"]

# ---- service (default target): serves every *.onnx in $DPC_MODEL_DIR over HTTP ----
FROM python AS service
RUN useradd --system --uid 10001 --user-group --no-create-home --shell /usr/sbin/nologin dpc
COPY --from=service-venv /opt/venv /opt/venv
# Policies: mount a volume at /models, or bake them in with --build-arg MODELS=<dir in the build context>.
ARG MODELS=deploy/models
COPY ${MODELS}/ /models/
WORKDIR /app
COPY service/ service/
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    DPC_MODEL_DIR=/models \
    DPC_HOST=0.0.0.0 \
    DPC_PORT=8000 \
    DPC_WORKERS=1
USER 10001:10001
EXPOSE 8000
# The image has no curl: the check is a Python one-liner (urlopen raises, so exits 1, on anything but 2xx).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('DPC_PORT', '8000') + '/healthz', timeout=4)"]
CMD ["sh", "-c", "exec python -m service --model-dir \"$DPC_MODEL_DIR\" --host \"$DPC_HOST\" --port \"$DPC_PORT\" --workers \"$DPC_WORKERS\""]
