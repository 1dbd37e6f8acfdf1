# The service, the closed-loop emulator client against it, and opt-in profiles. docs/deployment.md explains them.
#
#   docker compose up service                     # serve every *.onnx in ./artifacts (DPC_MODELS to change it)
#   docker compose up                             # ... and run 14 days of the DPC loop against it -> ./reports/dpc
#   docker compose --profile train run --rm trainer     # train ./artifacts/policy.onnx (emulates data if absent)
#   docker compose --profile loadtest run --rm loadtest # 200 virtual buildings for 60 s -> ./reports/load
#
# The client, trainer and load test run as DPC_UID:DPC_GID so that what they write in ./reports and ./artifacts
# belongs to you: `export DPC_UID=$(id -u) DPC_GID=$(id -g)` first.
name: dpc-buildings

x-tools: &tools
  build:
    context: .
    target: trainer
  image: dpc-trainer:${DPC_TAG:-latest}
  user: "${DPC_UID:-10001}:${DPC_GID:-10001}"

services:
  service:
    build:
      context: .
      target: service
    image: dpc-service:${DPC_TAG:-latest}
    ports:
      - "${DPC_PUBLISH:-127.0.0.1:8000}:8000"
    environment:
      DPC_MODEL_DIR: /models
      DPC_WORKERS: ${DPC_WORKERS:-2}
    volumes:
      - type: bind
        source: ${DPC_MODELS:-./artifacts}
        target: /models
        read_only: true
    read_only: true
    tmpfs:
      - /tmp
    restart: unless-stopped
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3

  emulator:
    <<: *tools
    entrypoint: ["python", "-m", "emulator"]
    command: ["loop", "--url", "http://service:8000", "--days", "14", "--start", "2026-01-10", "--out", "/reports/dpc",
              "--no-progress"]
    volumes:
      - ./reports:/reports
    depends_on:
      service:
        condition: service_healthy

  loadtest:
    <<: *tools
    profiles: ["loadtest"]
    entrypoint: ["python", "-m", "emulator"]
    # --allow-remote: the load test refuses non-loopback targets unless told; here the target is the compose service.
    command: ["loadtest", "--url", "http://service:8000", "--allow-remote", "--buildings", "200", "--duration", "60",
              "--out", "/reports/load", "--no-progress"]
    volumes:
      - ./reports:/reports
    depends_on:
      service:
        condition: service_healthy

  trainer:
    <<: *tools
    profiles: ["train"]
    command: ["--data", "/data/sysid.csv", "--generate-days", "90", "--seed", "0", "--out", "/models/policy.onnx"]
    environment:
      HOME: /tmp
    volumes:
      - ./data:/data
      - ${DPC_MODELS:-./artifacts}:/models
